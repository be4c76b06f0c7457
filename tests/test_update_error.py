"""scripts/update_error.py on the CPU: each form's SF-RL updates from one state against float32
at full precision, the Pallas kernels in the interpreter (a small network whose decoder's last
two layers run as a chain)."""

import importlib.util
import json
import pathlib

import pytest

_spec = importlib.util.spec_from_file_location(
    "update_error", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "update_error.py"
)
update_error = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(update_error)

SMALL = [
    "--maze",
    "map1",
    "--env",
    "image_size=32",
    "--net",
    "conv_features=16,16,16",
    "conv_kernels=4,3,3",
    "conv_strides=2,1,1",
    "feature_dim=32",
    "decoder_features=32,16,16",
    "psi_hidden=64",
    "--fill",
    "32",
    "--num-envs",
    "16",
    "--impl",
    "interpret",
]


def test_float32_kernels_follow_the_reference_and_bf16_does_not(tmp_path, capsys):
    out = tmp_path / "u.json"
    assert (
        update_error.main(SMALL + ["--at", "1,3", "--forms", "float32-chain-gemm,bfloat16-matmul", "--out", str(out)])
        == 0
    )
    r = json.loads(out.read_text())
    assert r["at"] == [1, 3] and len(r["reference_losses"]) == 3 and r["seed"] == 0
    f32, bf16 = r["forms"]["float32-chain-gemm"], r["forms"]["bfloat16-matmul"]
    for n in ("1", "3"):
        for g in ("phi", "decoder", "psi"):
            assert f32["delta_rel"][n][g] < 1e-3, (n, g, f32["delta_rel"][n])  # the same steps, to f32 rounding
            assert 1e-3 < bf16["delta_rel"][n][g] < 1.0, (n, g, bf16["delta_rel"][n])  # bf16's own, not garbage
        assert f32["loss_rel"][n] and max(f32["loss_rel"][n].values()) < 1e-4
        leaf = f32["delta_rel_leaf"][n]  # per leaf: the decoder's chained kernels back in hwio, each as f32's
        assert "['decoder']['up_2']['kernel']" in leaf and "['phi']['conv_0']['kernel']" in leaf
        assert max(v for v in leaf.values() if v is not None) < 1e-3, leaf
    assert len(f32["losses"]) == 3 and set(f32["losses"][0]) == set(r["reference_losses"][0])
    # pairwise, on float32's scale: the f32 form is the reference to f32 rounding, so its distance
    # from bf16 is bf16's distance from float32
    pair = r["pairs"]["float32-chain-gemm vs bfloat16-matmul"]
    for n in ("1", "3"):
        for g in ("phi", "decoder", "psi"):
            assert pair[n][g] == pytest.approx(bf16["delta_rel"][n][g], rel=5e-2), (n, g)
    assert "float32-chain-gemm" in capsys.readouterr().out
    # --seed: another state (replay, batches, initial weights), so other losses from the first update
    out1 = tmp_path / "u1.json"
    assert (
        update_error.main(SMALL + ["--at", "1", "--forms", "bfloat16-matmul", "--seed", "1", "--out", str(out1)]) == 0
    )
    r1 = json.loads(out1.read_text())
    assert r1["seed"] == 1 and r1["reference_losses"][0] != r["reference_losses"][0]


def test_a_form_names_its_network_and_agent_changes():
    assert update_error.parse_form("bfloat16-chain-gemm+mu16") == (
        "bfloat16",
        "chain",
        "gemm",
        {"adam_mu_dtype": "bfloat16"},
    )
    assert update_error.parse_form("float32-xla") == ("float32", "xla", "hwio", {})
    assert update_error.parse_form("bfloat16-xla-gemm") is None
    assert update_error.parse_form("bfloat16-chain-gemm+encmm") is None  # network.encoder_impl was removed


def test_bad_input_is_refused(capsys):
    for args, says in (
        (["--forms", "bfloat16-chains"], "DTYPE-IMPL"),
        (["--forms", "float16-xla"], "float16-xla"),
        (["--forms", "bfloat16-xla-gemm"], "-gemm with"),
        (["--at", "0,5"], "start at 1"),
        (["--fill", "30", "--num-envs", "16"], "multiple"),
    ):
        with pytest.raises(SystemExit):
            update_error.main(args)
        assert says in capsys.readouterr().err, args
