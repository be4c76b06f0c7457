"""Compiling a stage's programs in worker threads while the main thread runs (run.background_compile),
and where compiled programs are kept between runs (run.compile_cache)."""

from __future__ import annotations

import concurrent.futures
import logging
import os

from sfjax.agent.stage import CompileJobs

log = logging.getLogger("sfjax.train")


CACHE_DIR = ".jaxcache"


def use_compile_cache(setting: str, run_dir: str) -> str | None:
    """Point JAX's persistent compilation cache where run.compile_cache says, before the run's first
    compile; returns the directory in use (None: off). "auto" keeps a directory the caller named
    (JAX_COMPILATION_CACHE_DIR, jax.config) and else uses CACHE_DIR beside the run directory, so the
    runs and sweep jobs under one parent share their programs."""
    import jax

    if setting == "off" or not jax.config.jax_enable_compilation_cache:
        return None
    named = jax.config.jax_compilation_cache_dir
    if setting == "auto":
        if named:
            return named
        setting = os.path.join(os.path.dirname(os.path.abspath(run_dir)), CACHE_DIR)
    if setting != named:
        jax.config.update("jax_compilation_cache_dir", setting)
    return setting


class BackgroundCompiler:
    """Compiles a stage's programs (``Stage.compile_jobs``: its periodic tests, its chunk, its
    final tests) in worker threads from the stage's start, while the main thread compiles and runs
    the A* test, the first periodic tests and the chunks. XLA compiles on the host, one program per
    thread, so the stage start waits for the longest compile instead of their sum, and the final
    tests' compiles hide behind the training. The next stage's jobs and A* test are queued behind
    them (``Loop.prefetch``), so they are done while this stage trains. Before the loop runs a part
    it waits for that part's jobs of that stage (``wait``), so no program is compiled twice.
    A failed job only costs the compile it was meant to save: it is logged and the program
    compiles inline. On the GPU a background compile autotunes its kernels while the first tests
    run: short, small kernels beside it."""

    WORKERS = 3  # one program each of eval, chunk, final at a time; at most cpu_count - 1

    def __init__(self, enabled: bool):
        self.enabled, self.pool, self.futures = enabled, None, {}  # futures: {stage k: {part: [future]}}
        self.queued: set = set()  # stages whose compile jobs are queued

    def _pool(self):
        if self.pool is None:
            workers = max(1, min(self.WORKERS, (os.cpu_count() or 2) - 1))
            self.pool = concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="sfjax-compile")
        return self.pool

    def submit(self, stage, ts, tasks, k: int = 0) -> None:
        """Queue stage k's compile jobs for states shaped like ``ts`` (or its ``abstract_state()``),
        unless they are queued already (a stage prefetched while the one before it trained)."""
        if not (self.enabled and isinstance(stage, CompileJobs)) or k in self.queued:
            return
        from sfjax.agent.trainer import shapes_of

        self.queued.add(k)
        jobs = stage.compile_jobs(shapes_of(ts), tasks)  # shapes taken now: run_chunk donates ts
        pool, mine = self._pool(), self.futures.setdefault(k, {})
        for part, part_jobs in jobs.items():
            mine.setdefault(part, []).extend(pool.submit(job) for job in part_jobs)

    def submit_call(self, k: int, part: str, fn) -> None:
        """Queue one more job for stage k (e.g. its A* test), waited for like a compile."""
        if self.enabled:
            self.futures.setdefault(k, {}).setdefault(part, []).append(self._pool().submit(fn))

    def wait(self, k: int, part: str | None = None, cancel_pending: bool = False) -> None:
        """Block until stage k's ``part`` programs (None: every part's) are compiled (a no-op once
        waited for, or if none). ``cancel_pending``: a job still queued is dropped instead (the
        caller does the work itself rather than wait behind other jobs)."""
        parts = self.futures.get(k, {})
        for p in list(parts) if part is None else [part]:
            for future in parts.pop(p, []):
                if cancel_pending and future.cancel():
                    continue
                try:
                    future.result()
                except Exception as e:  # noqa: BLE001 - the program compiles inline instead
                    log.warning(
                        "stage %d: background compile of a %s program failed (%s: %s); compiling it inline",
                        k,
                        p,
                        type(e).__name__,
                        e,
                    )

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = None
