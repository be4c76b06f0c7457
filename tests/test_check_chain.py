"""scripts/check_chain.py on the CPU (the kernels in Pallas' interpreter): the chain is checked
against the per-layer kernels and both against the exact values, and a chain off by more than
--tol fails."""

import importlib.util
import json
import pathlib

_spec = importlib.util.spec_from_file_location(
    "check_chain", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "check_chain.py"
)
check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(check)

SMALL = ["--seeds", "1", "--batch", "1", "--reps", "1", "--impl", "interpret"]


def test_the_chain_is_checked_against_the_per_layer_kernels(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert check.main(SMALL + ["--out", str(out)]) == 0
    r = json.loads(out.read_text())
    names = {"out", "dx", "dw_0", "dw_1", "dw_2", "db_0", "db_1", "db_2"}
    assert set(r["chain"]["rel_diff_per_layer"]) == names
    # the same bf16 rounding points: the values and dx / dw agree to float32 rounding, the biases'
    # sums (float32 in the chain's epilogue, of bf16 values per layer) to bf16's
    assert r["chain"]["worst_per_layer"] < 1e-2
    for form in ("chain", "per_layer"):
        assert set(r[form]["rel_diff_exact"]) == names and r[form]["ms"] > 0
    assert r["chain_over_per_layer"] > 0
    assert "ok" in capsys.readouterr().out


def test_a_chain_off_by_more_than_tol_fails(capsys):
    assert check.main(SMALL + ["--tol", "1e-9"]) == 1
    assert "FAILED" in capsys.readouterr().out
