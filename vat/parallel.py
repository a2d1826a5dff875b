"""Parallel work through Dask (``dask.distributed``): the stages hand their independent
pieces (cameras, image chunks, track pairs, track clouds, models) to :class:`Workers`, which sends them as tasks
to a Dask cluster and gives the results back in the order the pieces were given, so the
stage combines them exactly as a one-worker run would.

The cluster: by default a ``LocalCluster`` with one single-threaded worker process per
core, started by ``vat run`` the first time a stage has work for it and closed at the end;
``parallel.scheduler: tcp://HOST:PORT`` (``--scheduler``) sends the same tasks to a running
Dask cluster instead (its workers must see the workspace at the same path, e.g. on a shared
file system, and have vat installed).  ``parallel.workers: 1`` starts a one-worker cluster
(the baseline the speed-up is measured against).  A stage function called without
``workers`` (from Python, in tests) runs its tasks one after another in this process, the
same task functions in the same order.

A worker process that dies (killed, out of memory) is restarted by its nanny and Dask runs
its tasks again elsewhere; a task that kills ``allowed-failures`` workers stops the stage
with one line naming it, and so does a local cluster left with no worker for
``NO_WORKERS_TIMEOUT_S``.  Stages write their outputs only when every task is back, so a
re-run resumes from the stage that stopped.

Between stages the workers of our own local cluster are restarted (fresh processes): a
process that has run a stage keeps most of what it took from the system, freed or not.  The
restart comes when the next stage sends its first task, so a stage with no tasks and the
end of the run pay none.  A restart that fails or leaves fewer workers than asked for is not
trusted: the cluster is closed and that stage starts a new one.
"""
from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from functools import lru_cache

from .errors import VatError

_CACHE: dict = {}
_IN_TASK = False

NO_WORKERS_TIMEOUT_S = 120.0
"""How long a task of our local cluster may wait with no worker alive before it fails (the
stage then stops with one line) instead of waiting for ever: far above a nanny's restart of a
killed worker (about a second here)."""
RESTART_TIMEOUT_S = 60.0
"""How long the restart between stages may take before the cluster is replaced."""
WORKER_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(8 << 20), "MALLOC_TRIM_THRESHOLD_": str(16 << 20)}
"""glibc's malloc thresholds for our local cluster's workers (replacing Dask's nanny setting,
``MALLOC_TRIM_THRESHOLD_=65536``).  With Dask's, glibc also stops raising its mmap threshold,
so every array of 128 kB or more is a fresh mmap whose pages fault in again, and every free
above 64 kB at the heap's top goes back at once: the model stage's arrays over many
candidate boxes (up to 6 MB) and every decoded 1920x1080 frame (6.2 MB) paid that.  Here
arrays up to 8 MB reuse the heap, larger ones (the OCR's tensors on a large crop) are
mapped and returned when freed, and the heap's top is trimmed beyond twice that (glibc's
own rule for its dynamic thresholds); what a task freed goes back after it
(``release_memory`` in ``_run_task``), and the workers restart between stages.  Measured
(``tools/bench_pipeline.py thesis_sunny --workers 2``, one window): Dask's setting 140.3 s,
peak 816 MB; no thresholds at all 86.9 and 91.0 s, 1137 and 1072 MB; these 92.8 s, 993 MB.
The model stage alone in one process: 18.0 s with glibc's own, 37.4 s with Dask's."""


def task_threads() -> int:
    """Threads a library call may use: 1 inside a Dask worker's task (the cluster has one
    worker per core), 0 (the library's default: every core) anywhere else."""
    return 1 if _IN_TASK else 0


def worker_cache(key, factory):
    """A per-process object (an ONNX session, the OCR engine) built once and kept for the
    process's later tasks: each Dask worker builds its own on its first task."""
    if key not in _CACHE:
        _CACHE[key] = factory()
    return _CACHE[key]


def task_survey(workspace: str):
    """The survey of ``workspace`` as a task sees it: loaded once per worker process (its
    images are not checked again: the stage's own process did that)."""
    from .survey import load_survey
    return worker_cache(("survey", workspace), lambda: load_survey(workspace, check_images=False))


def _single_threaded():
    """One thread per task inside a worker: the cluster has one worker per core, and a
    library that spreads each call over every core would make them fight."""
    import cv2
    cv2.setNumThreads(1)


def release_memory() -> None:
    """Hand the heap's free memory back to the system (glibc's ``malloc_trim``; nothing
    elsewhere).  What a stage freed (an OCR engine, its largest crops' buffers) otherwise
    stays resident in the process through the stages that follow; Dask's documentation
    ("memory not released back to the OS") calls the same function."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, looked up once per process; None where there is none."""
    import ctypes
    import ctypes.util
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):  # not glibc
        return None


def _forget():
    import gc
    _CACHE.clear()
    from . import codes
    codes.forget_engine()
    gc.collect()
    release_memory()


def _run_task(fn, args):
    global _IN_TASK
    _single_threaded()
    _IN_TASK = True
    try:
        return fn(*args)
    finally:  # what the task freed goes back to the system before the next (WORKER_MALLOC_ENV)
        release_memory()


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Workers:
    """Where a stage's tasks run: a Dask client (``client``), or this process when it is
    None.  ``map`` is the one call the stages use."""

    def __init__(self, n_workers: int = 0, scheduler: str = "", log=print, inline: bool = False):
        if n_workers < 0:
            raise VatError("parallel.workers", f"must be 0 (one per core) or more, got {n_workers}")
        self.requested = n_workers if n_workers > 0 else default_workers()
        self.scheduler = scheduler
        self.log = log
        self.inline = inline
        self.client = None
        self._cluster = None
        self._stale = False  # our local cluster's workers ran a stage since their last restart

    @classmethod
    def here(cls, log=print) -> "Workers":
        """Tasks run one after another in this process (no cluster)."""
        return cls(1, log=log, inline=True)

    def _start(self):
        if self.inline:
            return
        if self.client is not None:
            if self._stale:
                self._restart()
            if self.client is not None:
                return
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as e:  # pragma: no cover - dask is a dependency
            raise VatError("parallel", f"dask.distributed is not installed ({e})")
        t0 = time.time()
        if self.scheduler:
            try:
                self.client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as e:
                raise VatError("--scheduler", f"no Dask scheduler answers at {self.scheduler} ({e})")
            n = len(self.client.scheduler_info().get("workers", {}))
            self.log(f"parallel: connected to the Dask scheduler at {self.scheduler} ({n} workers)")
        else:
            import dask
            with dask.config.set({"distributed.scheduler.no-workers-timeout": f"{NO_WORKERS_TIMEOUT_S}s",
                                  **{f"distributed.nanny.pre-spawn-environ.{k}": v for k, v in WORKER_MALLOC_ENV.items()}}):
                self._cluster = LocalCluster(n_workers=self.requested, threads_per_worker=1, processes=True,
                                             dashboard_address=":0", silence_logs=logging.ERROR,
                                             env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
            self.client = Client(self._cluster)
            self.log(f"parallel: started a local Dask cluster, {self.requested} worker processes "
                     f"({time.time() - t0:.1f} s)")

    @property
    def n(self) -> int:
        if self.inline:
            return 1
        self._start()
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def share(self, obj):
        """``obj`` as an argument for the tasks that follow: sent once to every worker
        (Dask's ``scatter``, broadcast) instead of with each task; itself where the tasks
        run here."""
        if self.inline:
            return obj
        self._start()
        return self.client.scatter(obj, broadcast=True, hash=False)

    def map(self, fn, items: list, label: str = "tasks", log=None, every: float = 10.0,
            sizes: list | None = None, unit: str = "tasks", final: bool = True) -> list:
        """``fn(*item)`` for every item (a tuple of arguments), results in the items' order.
        Progress (done of total ``unit``, time left; ``sizes``: how many units each item
        holds) is logged about every ``every`` seconds, and at the end (unless not ``final``)."""
        log = log or self.log
        items = list(items)
        if not items:
            return []
        sizes = list(sizes) if sizes is not None else [1] * len(items)
        total = sum(sizes)
        t0 = last = time.time()
        if self.inline:
            out = []
            kept = set(_CACHE)
            done = 0
            try:
                for k, it in enumerate(items):
                    out.append(fn(*it))
                    done += sizes[k]
                    if time.time() - last >= every and k + 1 < len(items):
                        last = time.time()
                        _progress(log, label, done, total, unit, t0)
            finally:  # what the tasks built here lives as long as this call, not as long as the process
                for key in set(_CACHE) - kept:
                    del _CACHE[key]
            if final:
                _progress(log, label, total, total, unit, t0)
            return out
        self._start()
        from dask.distributed import as_completed
        from distributed.scheduler import KilledWorker, NoValidWorkerError, NoWorkerError
        tag = f"{label.replace(' ', '-').replace(':', '')}-{os.urandom(4).hex()}"
        futures = [self.client.submit(_run_task, fn, it, pure=False, key=f"{tag}-{k}") for k, it in enumerate(items)]
        index = {f.key: k for k, f in enumerate(futures)}
        out = [None] * len(items)
        done = 0
        try:
            for fut in as_completed(futures):
                k = index[fut.key]
                out[k] = fut.result()  # a task's exception is raised here (a VatError crosses intact)
                fut.release()  # the worker may forget the task, its arguments and its result
                done += sizes[k]
                if time.time() - last >= every and done < total:
                    last = time.time()
                    _progress(log, label, done, total, unit, t0)
        except KilledWorker as e:
            self.client.cancel(futures)
            raise VatError(label, f"a task killed its Dask worker again and again ({e.args[0] if e.args else e}); "
                                  "nothing was written for this stage, re-run to resume") from None
        except (NoWorkerError, NoValidWorkerError):
            self.client.cancel(futures)
            raise VatError(label, f"no Dask worker was alive for {NO_WORKERS_TIMEOUT_S:.0f} s; "
                                  "nothing was written for this stage, re-run to resume") from None
        except BaseException:
            self.client.cancel(futures)
            raise
        if final:
            _progress(log, label, total, total, unit, t0)
        return out

    def forget(self) -> None:
        """Drop what the workers built for the last stage (ONNX sessions, the OCR engine, the
        survey) so it does not stay in memory through the stages that follow.  The workers
        of our own local cluster are restarted (Dask's ``Client.restart``: fresh processes):
        freed memory mostly stays with the process that freed it (``vat run`` on
        ``thesis_sunny``, two workers: peak of all processes 1103 MB with ``_forget`` alone,
        781 MB with restarts, the same models).  The restart waits for the next stage that
        has tasks (the first ``map``, ``share`` or ``n``): a stage with none (``inventory``)
        and the end of the run (the cluster is closed) cost no restart.  A cluster reached
        with ``--scheduler`` is someone's to manage: its workers only forget, at once."""
        if self.client is None:
            return
        if self._cluster is None:
            try:
                self.client.run(_forget)
            except Exception:  # a worker that went away has nothing left to forget
                pass
            return
        self._stale = True

    def _restart(self) -> None:
        """The restart ``forget`` asked for.  One that raises, brings back fewer workers than
        asked for, or whose workers do not run a first task within ``RESTART_TIMEOUT_S``
        closes the cluster with one line, and the stage starts a new one."""
        self._stale = False
        try:
            self.client.restart(timeout=RESTART_TIMEOUT_S, wait_for_workers=True)
            alive = len(self.client.scheduler_info().get("workers", {}))
            why = None if alive >= self.requested else f"{alive} of {self.requested} workers came back"
            if why is None:  # registered is not yet running: a task must come back (seen on a loaded machine)
                self.client.submit(os.getpid, pure=False).result(timeout=RESTART_TIMEOUT_S)
        except Exception as e:  # a timeout, a nanny that failed to start its worker
            why = f"{type(e).__name__}: {e}".strip().rstrip(":")
        if why is not None:
            self.log(f"parallel: restarting the workers between stages failed ({why}); "
                     "this stage starts a new local cluster")
            try:
                self.close()  # detaches the client and cluster first, so a failing close leaves us clean
            except Exception:
                pass

    def close(self):
        client, cluster = self.client, self._cluster
        self.client = self._cluster = None
        self._stale = False
        try:
            if client is not None:
                client.close()
        finally:
            if cluster is not None:
                cluster.close()


def _progress(log, label, done, total, unit, t0):
    el = time.time() - t0
    if done >= total:
        log(f"{label}: {total}/{total} {unit} done in {el:.1f} s")
    else:
        log(f"{label}: {done}/{total} {unit}, {el:.0f} s elapsed, about {el / max(done, 1) * (total - done):.0f} s left")


@contextmanager
def workers_for(cfg, log=print):
    """The run's :class:`Workers` from the ``parallel`` settings; the cluster starts on the
    first task and is closed on leaving."""
    w = Workers(cfg.workers, cfg.scheduler, log)
    try:
        yield w
    finally:
        w.close()


def chunks(seq: list, n_chunks: int) -> list[list]:
    """``seq`` cut into at most ``n_chunks`` contiguous runs of near-equal length (order kept)."""
    seq = list(seq)
    n_chunks = max(1, min(n_chunks, len(seq)))
    size, extra = divmod(len(seq), n_chunks)
    out, i = [], 0
    for k in range(n_chunks):
        j = i + size + (1 if k < extra else 0)
        out.append(seq[i:j])
        i = j
    return [c for c in out if c]
