"""Stopping on SIGTERM / SIGINT: at the next chunk boundary with a checkpoint, or at once when the
run has nothing unsaved.

The loop checks ``StopRequest.signum`` between chunks: it writes a checkpoint and raises
``Stopped`` (exit status ``STOPPED_RC``). A signal that comes while the main thread is in a long
call -- an XLA compile, a test, start-up -- would wait for that call; so the command line's
request (``watch=True``) also has a watcher thread, woken at once by the signal
(``signal.set_wakeup_fd``). If the main thread has not stopped within ``WAIT`` seconds and the run
has nothing that a resume would not redo (no chunk has ended since its last checkpoint, no
checkpoint is being written: ``unsaved`` / ``saving``), the watcher ends the process with
``STOPPED_RC`` itself, as a kill -9 would but with the one line: the compile or test in flight is
abandoned and done again by the resume. With chunks unsaved it waits for the chunk boundary.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time

log = logging.getLogger("sfjax.train")

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
STOPPED_RC = 3  # exit status of a run stopped by a signal after writing its checkpoint (resumable)


class Stopped(SystemExit):
    """SIGTERM / SIGINT arrived: the run saved a checkpoint at the end of its current chunk and
    stops (a SystemExit, so a -m sweep stops too instead of starting its next job)."""

    def __init__(self, msg: str):
        super().__init__(STOPPED_RC)
        self.msg = msg


def _say(line: str) -> None:
    """One line on stderr without Python's locks (the watcher thread may write it while the main
    thread holds them)."""
    try:
        os.write(2, f"sfjax.train: {line}\n".encode())
    except OSError:
        pass


class StopRequest:
    """While installed, the first SIGTERM / SIGINT sets ``signum`` (the loop checks it between
    chunks); a second one of the same kind acts as usual (kills the process). ``watch``: also end
    the process within ``WAIT`` seconds of the signal when nothing is unsaved (the command line's;
    a programmatic run, e.g. in a notebook, is never ended under its caller)."""

    WAIT = 2.0
    _active: StopRequest | None = None

    def __init__(self, watch: bool = False):
        self.signum = None
        self.watch = watch
        self.unsaved = False  # a chunk ended since the last checkpoint
        self.saving = False  # a checkpoint is being written
        self.where = "while starting"  # for the watcher's line
        self.run_dir = None
        self._old = {}
        self._wakeup = None
        self._owner = False

    @classmethod
    def active(cls) -> StopRequest | None:
        """The installed request (the command line installs one for the whole process)."""
        return cls._active

    def install(self):
        if threading.current_thread() is not threading.main_thread():  # signal.signal's rule
            return self
        for sig in STOP_SIGNALS:
            self._old[sig] = signal.signal(sig, self._handle)
        StopRequest._active = self
        if self.watch:
            r, w = socket.socketpair()
            r.setblocking(True)
            w.setblocking(False)
            self._wakeup = (r, w, signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False))
            threading.Thread(target=self._watch, args=(r,), name="sfjax-stop", daemon=True).start()
        return self

    def _handle(self, signum, frame):
        self.signum = signum
        signal.signal(signum, self._old.get(signum, signal.SIG_DFL))

    def _watch(self, r: socket.socket) -> None:
        data = b""
        while not (data and data[0] in STOP_SIGNALS):  # (other signals with Python handlers write here too)
            try:
                data = r.recv(1)
            except OSError:
                return
            if not data or StopRequest._active is not self:
                return
        signum = self.signum or data[0]
        t0 = time.monotonic()
        while StopRequest._active is self:
            if time.monotonic() - t0 >= self.WAIT and not (self.unsaved or self.saving):
                what = f"{self.run_dir} " if self.run_dir else ""
                _say(
                    f"{signal.Signals(signum).name}: {what}stopped {self.where}, with nothing unsaved (what was in "
                    "flight, e.g. a compile, is done again); continue it with resume=true (resume=auto in a -m sweep)"
                )
                os._exit(STOPPED_RC)
            time.sleep(0.05)

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}
        if StopRequest._active is self:
            StopRequest._active = None
        if self._wakeup is not None:
            r, w, old_fd = self._wakeup
            signal.set_wakeup_fd(old_fd)
            w.close()  # the watcher's recv returns
            self._wakeup = None

    def check(self, run_dir: str, where: str) -> None:
        """Raise Stopped if a signal came (the caller has saved what there was to save)."""
        if self.signum is not None:
            raise Stopped(
                f"{signal.Signals(self.signum).name}: {run_dir} stopped {where} with its checkpoint "
                "written; continue it with resume=true (resume=auto in a -m sweep)"
            )


def stopped_line(e: Stopped) -> None:
    log.warning("%s", e.msg)
    print(f"sfjax.train: {e.msg}", file=sys.stderr)
