"""scripts/diag_dw.py on the CPU (the dw kernel in Pallas' interpreter, which is exact where
Triton's pipelined code was not): every variant, the in-kernel bias sums included, is the exact
product to float32 rounding; the module's launch constants are put back after each variant; a
bad variant or layer is refused before anything compiles; a checked variant that is off fails."""

import importlib.util
import json
import pathlib

import pytest

_spec = importlib.util.spec_from_file_location(
    "diag_dw", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "diag_dw.py"
)
diag = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(diag)

SMALL = ["--interpret", "--seeds", "2", "--batch", "1", "--layers", "up_3"]


def test_every_variant_is_exact_in_the_interpreter(tmp_path):
    from sfjax.kernels import implicit_gemm as ig

    saved = {k: getattr(ig, k) for k in ("DW_NUM_STAGES", "BLOCK_N", "BLOCK_K", "DW_MIN_PROGRAMS")}
    out = tmp_path / "d.json"
    variants = "default,sums,sums_bn64_stages1,sums_one_seed,shifts_bn64"
    assert diag.main(SMALL + ["--variants", variants, "--reps", "1", "--out", str(out)]) == 0
    assert {k: getattr(ig, k) for k in saved} == saved
    rows = json.loads(out.read_text())["rows"]
    assert [r["variant"] for r in rows] == variants.split(",")
    for r in rows:
        assert r["rel"] < 1e-5, r  # float32 sums of the same bf16 products
        assert len(r["by_shift"]) == 4 and r["share_over_1pct"] == 0
        assert r["ms"] is not None and r["ms"] > 0
        if r["variant"].startswith("sums"):
            assert r["db_rel"] < 1e-5, r  # the kernel's column sums: the bias's gradient
    by = {r["variant"]: r for r in rows}
    assert len(by["sums_bn64_stages1"]["by_col_block"]) == 4  # n = 256 in blocks of 64
    assert len(by["sums"]["by_seed"]) == 2 and len(by["sums_one_seed"]["by_seed"]) == 1


def test_bad_names_are_refused(capsys):
    with pytest.raises(SystemExit):
        diag.main(["--variants", "default,fast"])
    assert "valid:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diag.main(["--layers", "conv_0"])  # an encoder layer: no block form
    assert "not a decoder layer" in capsys.readouterr().err


def test_an_off_checked_variant_fails(monkeypatch):
    real = diag.exact_dw
    monkeypatch.setattr(diag, "exact_dw", lambda x, g, s: (lambda r: (1.05 * r[0], r[1]))(real(x, g, s)))
    assert diag.main(SMALL + ["--variants", "default"]) == 1


def test_best_launch_is_the_fastest_exact_one():
    row = lambda layer, v, ms, rel=1e-6: dict(layer=layer, variant=v, ms=ms, rel=rel)
    rows = [
        row("up_2", "default", 1.0),
        row("up_3", "default", 1.0),
        row("up_2", "shifts", 0.5),
        row("up_3", "shifts", 0.6),
        row("up_2", "tune_bn256", 0.1, rel=0.05),
        row("up_3", "tune_bn256", 0.1),  # off: no
        row("up_2", "sums", 0.1),
        row("up_3", "sums", 0.1),  # the sums form: never
        row("up_2", "tune_warps8", 0.2),
    ]  # one layer only (the other failed): no
    assert diag.best_launch(rows, 1e-3, 0.03) == {"DW_SHIFTS_TOGETHER": 4}
    assert diag.best_launch(rows, 1e-3, 0.5) == {}  # 1.1 vs 2.0 ms: not 50% faster
    assert diag.best_launch([r for r in rows if r["variant"] != "default"], 1e-3, 0.0) == {}


def test_the_tuned_launches_set_dw_alone():
    """--best-out's launch goes to bench's --kernel: the tune_* variants set dw's own constants, so
    the forward and dx kernels keep theirs (the same constants for all slowed the update)."""
    from sfjax import bench

    for name, (attrs, _, _) in diag.VARIANTS.items():
        if name.startswith("tune_"):
            assert attrs and all(k.startswith("DW_") and k in bench.KERNEL_KNOBS for k in attrs), name


def test_best_out_writes_bench_arguments(tmp_path, monkeypatch):
    monkeypatch.setattr(diag, "best_launch", lambda rows, tol, margin: {"DW_SHIFTS_TOGETHER": 4, "NUM_WARPS": 8})
    out = tmp_path / "best"
    assert diag.main(SMALL + ["--variants", "default", "--reps", "1", "--best-out", str(out)]) == 0
    assert out.read_text().split() == ["--kernel", "DW_SHIFTS_TOGETHER=4", "--kernel", "NUM_WARPS=8"]
    with pytest.raises(SystemExit):
        diag.main(SMALL + ["--best-out", str(out)])  # no --reps: no times to choose by
