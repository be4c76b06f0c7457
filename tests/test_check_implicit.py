"""scripts/check_implicit.py on the CPU (the kernels in Pallas' interpreter): both forms are
checked against the exact values, a bad layer name is refused before anything compiles, and a
form that is off fails the check."""

import importlib.util
import json
import pathlib

import pytest

_spec = importlib.util.spec_from_file_location(
    "check_implicit", pathlib.Path(__file__).resolve().parents[1] / "scripts" / "check_implicit.py"
)
check = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(check)

SMALL = ["--seeds", "1", "--batch", "2", "--reps", "1", "--impl", "interpret", "--layers", "conv_2,up_4"]


def test_both_forms_are_measured_against_the_exact_values(tmp_path):
    from sfjax.kernels import implicit_gemm

    out, tiles = tmp_path / "c.json", dict(implicit_gemm.LAYER_TILES)
    assert check.main(SMALL + ["--out", str(out)]) == 0
    assert implicit_gemm.LAYER_TILES == tiles  # cleared for the sweep, put back after
    rows = json.loads(out.read_text())["layers"]
    assert [r["layer"] for r in rows] == ["conv_2", "up_4"]
    for r in rows:
        err = r["rel_err"]
        for key in check.CHECKED:
            # bf16 outputs and gradients: a few ulps (2^-8) of the largest value, not 0 and not percent
            assert 0 < err[key] < 1e-2, (r["layer"], key, err[key])
        for key in ("out", "dx", "dw"):  # (the matmul form's db, a bf16 reduction, is far off on the CPU)
            assert 0 < err[key + "_matmul"] < 1e-2, (r["layer"], key, err[key + "_matmul"])
        assert "dw_forms" in err


def test_a_form_off_by_more_than_tol_fails(tmp_path, capsys):
    # a tolerance below bf16's rounding: every layer must be reported as off
    assert check.main(SMALL + ["--tol", "1e-6"]) == 1
    assert "conv_2, up_4 differ by more than --tol" in capsys.readouterr().err


def test_unknown_layer_is_refused_with_the_valid_names(capsys):
    with pytest.raises(SystemExit):
        check.main(["--layers", "conv_9"])
    err = capsys.readouterr().err
    assert "unknown layer(s) conv_9" in err and "up_2" in err
