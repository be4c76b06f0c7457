"""A clean terminal: no notices when sfjax imports mujoco.mjx, log lines above the progress bar.
Cheap: one interpreter started, no env built."""

import logging
import os
import subprocess
import sys

from sfjax import runlog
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


def test_log_lines_go_through_tqdm_write_while_the_bar_is_shown(monkeypatch, capsys):
    from tqdm import auto as tqdm_auto

    written = []
    write = tqdm_auto.tqdm.write
    monkeypatch.setattr(tqdm_auto.tqdm, "write", staticmethod(lambda s, **kw: written.append(s) or write(s, **kw)))
    console = logging.StreamHandler(sys.stderr)
    root = logging.getLogger()
    monkeypatch.setattr(root, "handlers", root.handlers + [console])
    before = list(root.handlers)
    log = logging.getLogger("sfjax.test_terminal")
    monkeypatch.setattr(log, "level", logging.INFO)
    bar = runlog.Progress(total=10)
    assert console not in root.handlers  # replaced by tqdm's handler while the bar is up
    log.info("a test above the bar")
    bar.update(5)
    bar.close()
    assert written == ["a test above the bar"]
    assert root.handlers == before  # given back
    log.info("after the bar")
    assert written == ["a test above the bar"]
    err = capsys.readouterr().err
    assert "a test above the bar\n" in err and "after the bar\n" in err


def test_no_bar_no_redirect():
    root = logging.getLogger()
    before = list(root.handlers)
    runlog.Progress(total=10, enabled=False)
    assert root.handlers == before
