"""A clean terminal: no notices when sfjax imports mujoco.mjx. Cheap: one interpreter started, no
env built."""

import os
import subprocess
import sys

from sfjax.mazes import quiet_mjx


def test_importing_sfjax_mazes_prints_nothing():
    """mujoco.mjx prints two lines when its optional Warp backend is not installed; sfjax.mazes
    leaves them out (sfjax.mazes.quiet_mjx) and prints nothing else."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": root}
    p = subprocess.run([sys.executable, "-c", "import sfjax.mazes"], capture_output=True, text=True, env=env, cwd=root)
    assert p.returncode == 0, p.stderr
    assert (p.stdout, p.stderr) == ("", "")


def test_quiet_import_drops_only_the_missing_warp_notices(tmp_path, monkeypatch, capsys):
    (tmp_path / "noisy_mod.py").write_text(
        "print(\"Failed to import warp: No module named 'warp'\")\n"
        "print('Failed to import mujoco_warp: libcuda.so: cannot open shared object file')\n"
        "print(\"Failed to import mujoco_warp: No module named 'warp'\")\n"
        "VALUE = 3\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "noisy_mod", raising=False)
    mod = quiet_mjx.quiet_import("noisy_mod")
    assert mod.VALUE == 3
    assert capsys.readouterr().out == "Failed to import mujoco_warp: libcuda.so: cannot open shared object file\n"
    assert quiet_mjx.quiet_import("noisy_mod") is mod  # imported once
