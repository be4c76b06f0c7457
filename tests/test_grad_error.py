"""scripts/grad_error.py on the CPU: every form's bf16 gradients against float32, per parameter,
with the implicit kernels in Pallas' interpreter."""

import importlib.util
import json
import pathlib

_spec = importlib.util.spec_from_file_location(
    "grad_error", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "grad_error.py"
)
grad_error = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(grad_error)


def test_every_parameter_gets_its_bf16_error(tmp_path, capsys):
    out = tmp_path / "g.json"
    assert grad_error.main(["--forms", "xla,implicit", "--impl", "interpret", "--batch", "1", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["impl"] == "interpret" and r["batch"] == 1
    xla, imp = r["forms"]["xla"], r["forms"]["implicit"]
    assert set(xla) == set(imp) and len(xla) > 20  # the same parameter tree in both layouts
    for rel in (xla, imp):
        # bf16 is not float32 (no error would mean the reference was not float32), and not garbage
        assert all(0 < v < 0.5 for v in rel.values()), rel
    for form in ("xla", "implicit"):  # rounding to nearest: the error's part along g is well under its size
        assert set(r["along"][form]) == set(xla)
        kernels = [n for n in xla if n.endswith(("['kernel']", "['w']", "['w1']", "['w2']"))]  # thousands of entries
        assert len(kernels) > 10
        assert all(abs(r["along"][form][n]) < 0.5 * r["forms"][form][n] for n in kernels), r["along"][form]
    # the heads after φ are dense layers outside any kernel: the same bf16 sums in both forms
    for name in xla:
        if "['psi']" in name or "['omega']" in name or "['B']" in name:
            assert abs(xla[name] - imp[name]) <= 1e-6 + 1e-3 * xla[name], name
    # the forward's outputs too (what acting computes): every one, bf16-close to float32
    assert set(r["outputs"]["xla"]) == set(r["outputs"]["implicit"]) >= {"['phi']", "['psi']", "['s_hat']"}
    assert all(0 < v < 0.1 for f in ("xla", "implicit") for v in r["outputs"][f].values()), r["outputs"]
    printed = capsys.readouterr().out
    assert "['params']['decoder']['up_4']['kernel']" in printed and "['s_hat']" in printed


def test_an_unknown_form_is_refused(capsys):
    assert grad_error.main(["--forms", "xla,blocks2"]) == 2
    err = capsys.readouterr().err
    assert "blocks2" in err and "chain" in err


def test_vmapped_seeds_each_meet_their_own_reference(tmp_path):
    """--seeds 2: the trainer's vmapped form, each seed (its own weights and inputs) against its own
    unvmapped float32 reference; a batching rule that mixed the seeds up would be O(1) off."""
    out = tmp_path / "g.json"
    assert (
        grad_error.main(
            ["--forms", "implicit", "--impl", "interpret", "--batch", "1", "--seeds", "2", "--out", str(out)]
        )
        == 0
    )
    r = json.loads(out.read_text())
    assert r["seeds"] == 2 and len(r["forms"]["implicit"]) > 20
    assert all(0 < v < 0.5 for v in r["forms"]["implicit"].values()), r["forms"]
    assert all(0 < v < 0.1 for v in r["outputs"]["implicit"].values()), r["outputs"]
    assert grad_error.main(["--seeds", "0"]) == 2
