"""``python -m sfjax.bench``: the record format of docs/results/bench.json, on tiny CPU sizes."""

import json

import pytest

from sfjax import bench
from sfjax.bench import train_bench

FIELDS = {"value", "unit", "device", "jax", "n", "maze", "command", "date"}
# A paper-shaped network at toy widths, so that XLA:CPU compiles the update in seconds.
TINY_NET = [
    "--net",
    "conv_features=8,8,8",
    "conv_kernels=4,3,3",
    "conv_strides=2,2,1",
    "feature_dim=16",
    "decoder_features=8,8",
    "psi_hidden=16",
]


def _load(path):
    with open(path) as f:
        return json.load(f)


@pytest.mark.slow  # whole benchmark runs: minutes of XLA:CPU compiles each
def test_bench_env_writes_the_contract_records(tmp_path):
    out = tmp_path / "bench.json"
    bench.main(
        [
            "env",
            "--maze",
            "map1",
            "--n",
            "4,8",
            "--n-ref",
            "2",
            "--steps",
            "1",
            "--reps",
            "1",
            "--env",
            "image_size=8",
            "--out",
            str(out),
        ]
    )
    recs = _load(out)
    for name in (
        "env.render.fused",
        "env.render.mjx_ray",
        "env.render.fused_pixels",
        "env.step",
        "env.physics",
        "env.step.n8",
        "env.physics.n8",
        "env.render.fused_over_mjx_ray",
        "env.render.fused_pixels_over_mjx_ray",
        "env.render.fused_over_fused_pixels",
    ):
        assert name in recs, name
        assert FIELDS <= set(recs[name]) and recs[name]["value"] > 0, name
    assert recs["env.step"]["n"] == 4 and recs["env.step.n8"]["n"] == 8
    assert recs["env.render.mjx_ray"]["n"] == 2 and recs["env.render.fused"]["unit"] == "frames/s"
    # the contract's fused caster is the default one (columns); the per-pixel one is fused_pixels
    assert recs["env.render.fused"]["renderer"] == "columns" and recs["env.render.fused_pixels"]["renderer"] == "fused"
    assert recs["env.render.fused_over_mjx_ray"]["value"] == pytest.approx(
        recs["env.render.fused"]["value"] / recs["env.render.mjx_ray"]["value"]
    )
    assert recs["env.step"]["renderer"] == "columns"  # the default renderer's step
    assert "env.step.columns" not in recs  # only timed separately when columns is not the default
    assert recs["env.step"]["env_overrides"] == {"image_size": 8}


def _small_fill(monkeypatch):
    # The records' format does not depend on how full the replay is; 256 env steps instead of
    # 2,048 make every fill and timed chunk (updates included) 8x shorter on the CI's CPU.
    monkeypatch.setattr(train_bench, "FILL", 256)


@pytest.mark.slow  # whole benchmark runs: minutes of XLA:CPU compiles each
def test_bench_train_writes_updates_per_s_for_each_k(tmp_path, monkeypatch):
    _small_fill(monkeypatch)
    out = tmp_path / "bench.json"
    # One variant besides the default keeps every record kind covered; each
    # more costs XLA:CPU compiles (tests/test_layers.py and tests/test_adam.py check their math).
    bench.main(
        [
            "train",
            "--maze",
            "map1",
            "--seeds",
            "2,3",
            "--reps",
            "1",
            "--updates",
            "2",
            "--num-envs",
            "8",
            "--variants",
            "bfloat16-matmul,bfloat16-matmul-gemm",
            "--breakdown",
            "--unfused",
            "--cost",
            "--profile",
            str(tmp_path / "prof"),
            "--hlo",
            str(tmp_path / "hlo"),
            "--env",
            "image_size=16",
        ]
        + TINY_NET
        + ["--out", str(out)]
    )
    recs = _load(out)
    for name in (
        "train.sf.updates_per_s.1seed",
        "train.sf.updates_per_s",
        "train.sf.updates_per_s.k3",
        "train.sf.env_steps_per_s",
        "train.sf.env_steps_per_s.2seeds",
    ):
        assert name in recs and FIELDS <= set(recs[name]) and recs[name]["value"] > 0, name
    assert recs["train.sf.updates_per_s"]["seeds"] == 2 and recs["train.sf.updates_per_s.k3"]["seeds"] == 3
    assert recs["train.sf.env_steps_per_s"]["num_envs"] == 8
    assert "train.sf.updates_per_s.float32-xla" not in recs  # --variants
    g = recs["train.sf.updates_per_s.bfloat16-matmul-gemm.k3"]  # its own parameters (another layout)
    assert g["conv_impl"] == "matmul" and g["kernel_layout"] == "gemm" and g["value"] > 0
    assert recs["train.sf.updates_per_s.bfloat16-matmul-gemm"]["seeds"] == 2
    assert "kernel_layout" not in recs["train.sf.updates_per_s.bfloat16-matmul"]
    assert "train.sf.updates_per_s.bfloat16-implicit" not in recs
    u = recs["train.sf.updates_per_s.unfused"]  # --unfused: the two-pass reference and the ratio
    assert u["fused_update"] is False and u["seeds"] == 2 and recs["train.sf.updates_per_s.1seed.unfused"]["value"] > 0
    ratio = recs["train.sf.fused_over_unfused"]["value"]
    assert abs(ratio - recs["train.sf.updates_per_s"]["value"] / u["value"]) < 1e-9 * ratio
    flops = recs["train.sf.flops_per_update"]["value"]  # --cost: XLA's count, a seed's share
    assert flops > 0 and recs["train.sf.bytes_per_update"]["value"] > 0
    for v in ("bfloat16-matmul", "bfloat16-matmul-gemm"):  # each variant's rate times the same FLOPs
        want = recs[f"train.sf.updates_per_s.{v}"]["value"] * flops / 1e12
        assert abs(recs[f"train.sf.tflop_per_s.{v}"]["value"] - want) < 1e-9 * want
    for part in ("sample", "eq6", "eq7", "fused", "decoder", "adam"):  # --breakdown: the default's parts, 1 and K seeds
        assert recs[f"train.sf.part.{part}"]["value"] > 0 and recs[f"train.sf.part.{part}.2seeds"]["n"] == 2
    assert recs["train.sf.part.decoder.2seeds.bfloat16-matmul-gemm"]["value"] > 0  # the other variant's decoder
    assert "train.sf.part.eq6.bfloat16-matmul-gemm" not in recs
    assert (tmp_path / "hlo" / "update_k2.hlo.txt.gz").stat().st_size > 0  # --hlo
    prof = _load(tmp_path / "prof" / "kernels.json")  # --profile: the trace's per-event summary
    assert prof["seeds"] == 2 and prof["kernels"] and prof["kernels"][0]["total_ms"] > 0
    assert abs(sum(k["share"] for k in prof["kernels"]) - 1.0) < 1e-6


def test_variant_suffixes_are_agent_changes_in_any_order():
    from sfjax.bench.train_bench import split_variant

    want = ("bfloat16-implicit-gemm", {"weight_copy": False, "adam_mu_dtype": "bfloat16"})
    assert split_variant("bfloat16-implicit-gemm+cast+mu16") == want
    assert split_variant("bfloat16-implicit-gemm+mu16+cast") == want
    assert split_variant("bfloat16-matmul") == ("bfloat16-matmul", {})
    assert split_variant("bfloat16-matmul+mu16+sr") == (
        "bfloat16-matmul",
        {"adam_mu_dtype": "bfloat16", "adam_mu_rounding": "stochastic"},
    )
    with pytest.raises(SystemExit, match=r"unknown --variants bfloat16-matmul\+fast; valid: .*\+mu16"):
        bench.main(["train", "--maze", "map1", "--variants", "bfloat16-matmul+fast"])


def test_bench_train_refuses_a_bad_kernel_constant():
    with pytest.raises(SystemExit, match="--kernel: unknown 'WARPS'; valid: .*DW_SHIFTS_TOGETHER"):
        bench.main(["train", "--maze", "map1", "--kernel", "WARPS=8"])
    with pytest.raises(SystemExit, match="--kernel NUM_WARPS: 'eight' is not an integer"):
        bench.main(["train", "--maze", "map1", "--kernel", "NUM_WARPS=eight"])
    # a repeated --kernel adds to the earlier ones (diag_dw --best-out writes one per constant):
    # the bad first one is still seen, not replaced by the second
    with pytest.raises(SystemExit, match="--kernel: unknown 'WARPS'"):
        bench.main(["train", "--maze", "map1", "--kernel", "WARPS=8", "--kernel", "DW_NUM_WARPS=8"])


@pytest.mark.slow  # whole benchmark runs: minutes of XLA:CPU compiles each
def test_bench_train_no_chunks_and_no_1seed_skip_their_records(tmp_path, monkeypatch):
    """... and --kernel sets implicit_gemm's launch constants before any trace, recorded."""
    from sfjax.kernels import implicit_gemm as ig

    monkeypatch.setattr(ig, "DW_SHIFTS_TOGETHER", ig.DW_SHIFTS_TOGETHER)  # put back after
    _small_fill(monkeypatch)
    out = tmp_path / "bench.json"
    # K = 1 is one seed's state vmapped, as every K's (it failed on a state without the seeds' axis)
    bench.main(
        [
            "train",
            "--maze",
            "map1",
            "--seeds",
            "1,2",
            "--reps",
            "1",
            "--updates",
            "1",
            "--num-envs",
            "4",
            "--variants",
            "bfloat16-matmul,bfloat16-matmul+mu16+cast",
            "--no-chunks",
            "--no-1seed",
            "--kernel",
            "DW_SHIFTS_TOGETHER=4",
            "--env",
            "image_size=16",
        ]
        + TINY_NET
        + ["--out", str(out)]
    )
    assert ig.DW_SHIFTS_TOGETHER == 4
    recs = _load(out)
    assert all(r["kernel_overrides"] == {"DW_SHIFTS_TOGETHER": 4} for r in recs.values())
    # a tuning run's records carry its constants in their names, so they replace no default record
    assert all(n.endswith("@DW_SHIFTS_TOGETHER=4") for n in recs), list(recs)
    recs = {n.split("@")[0]: r for n, r in recs.items()}
    assert recs["train.sf.updates_per_s"]["seeds"] == 1 and recs["train.sf.updates_per_s.k2"]["seeds"] == 2
    assert recs["train.sf.updates_per_s.bfloat16-matmul"]["value"] > 0
    assert "adam_mu_dtype" not in recs["train.sf.updates_per_s.bfloat16-matmul"]
    suffixed = recs["train.sf.updates_per_s.bfloat16-matmul+mu16+cast"]  # both suffixes, any order
    assert suffixed["value"] > 0 and suffixed["adam_mu_dtype"] == "bfloat16" and suffixed["weight_copy"] is False
    assert not [name for name in recs if "env_steps" in name]
    assert not [name for name in recs if "1seed" in name]  # --no-1seed


@pytest.mark.slow  # whole benchmark runs: minutes of XLA:CPU compiles each
def test_bench_eval_times_a_transfer_stage_s_tests_both_ways(tmp_path):
    out = tmp_path / "bench.json"
    bench.main(
        [
            "eval",
            "--maze",
            "map1,map2",
            "--reps",
            "1",
            "--num-envs",
            "4",
            "--eval-envs",
            "8",
            "--eval-steps",
            "64",
            "--env",
            "image_size=16",
        ]
        + TINY_NET
        + ["--out", str(out)]
    )
    recs = _load(out)
    for name in ("eval.alone", "eval.together", "eval.alone_over_together"):
        assert FIELDS <= set(recs[name]) and recs[name]["value"] > 0, name
        assert recs[name]["maze"] == "map1,map2" and recs[name]["tasks"] == 2 and recs[name]["n"] == 8
    assert recs["eval.alone"]["unit"] == "s" and len(recs["eval.alone"]["episodes"]) == 2
    assert recs["eval.alone_over_together"]["value"] == pytest.approx(
        recs["eval.alone"]["value"] / recs["eval.together"]["value"]
    )
    with pytest.raises(SystemExit, match="at least two maps"):
        bench.main(["eval", "--maze", "map1"])


@pytest.mark.slow  # two variants' updates compiled
def test_bench_train_goes_on_past_a_variant_that_fails(tmp_path, monkeypatch, capsys):
    # On a GPU a variant's kernels may fail at their first compile or run: the variants after it
    # must still be timed and written, and the bench must end with an error that names it.
    from sfjax.agent import trainer

    _small_fill(monkeypatch)
    build = trainer.build_model

    def build_or_fail(agent, net, env):
        if net.kernel_layout == "gemm":
            raise RuntimeError("Triton compile failed (simulated)")
        return build(agent, net, env)

    monkeypatch.setattr(trainer, "build_model", build_or_fail)
    out = tmp_path / "bench.json"
    with pytest.raises(SystemExit, match="bfloat16-matmul-gemm failed"):
        bench.main(
            [
                "train",
                "--maze",
                "map1",
                "--seeds",
                "2",
                "--reps",
                "1",
                "--updates",
                "1",
                "--num-envs",
                "4",
                "--variants",
                "bfloat16-matmul-gemm,bfloat16-matmul",
                "--no-chunks",
                "--no-1seed",
                "--env",
                "image_size=16",
            ]
            + TINY_NET
            + ["--out", str(out)]
        )
    recs = _load(out)
    assert recs["train.sf.updates_per_s.bfloat16-matmul"]["value"] > 0  # the one after the failure
    assert "train.sf.updates_per_s.bfloat16-matmul-gemm" not in recs
    assert "bfloat16-matmul-gemm: FAILED, no record: RuntimeError: Triton compile failed" in capsys.readouterr().out
