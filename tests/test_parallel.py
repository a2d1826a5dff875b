"""The stages' tasks on a Dask cluster: the same results as one worker and as no cluster,
results in order, errors that cross from a worker intact, and a killed worker that neither
hangs nor corrupts a run."""
from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from vat import pipeline
from vat.config import load_config
from vat.errors import VatError
from vat.parallel import Workers, chunks

dd = pytest.importorskip("dask.distributed")


@pytest.fixture(scope="module")
def two_workers():
    w = Workers(2, log=lambda *a: None)
    yield w
    w.close()


def _square(x):
    return x * x


def _fail(x):
    if x == 3:
        raise VatError(f"item {x}", "refused")
    return x


def _die_once(marker: str, x):
    """Kills its worker process the first time it runs (the marker file says so)."""
    if x == 5 and not Path(marker).exists():
        Path(marker).write_text("killed")
        os.kill(os.getpid(), signal.SIGKILL)
    return x + 100


def _always_die(x):
    os.kill(os.getpid(), signal.SIGKILL)


def _pid(_):
    return os.getpid()


def _cached(x):
    from vat.parallel import worker_cache
    return worker_cache(("test", x), lambda: [x] * 1000)[0]


def _cache_size():
    from vat import parallel
    return len(parallel._CACHE)


def _malloc_env(_):
    return tuple(os.environ.get(k) for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS"))


def test_our_workers_run_with_our_malloc_thresholds(two_workers):
    """Dask's nannies set MALLOC_TRIM_THRESHOLD_=65536 (every large array then a fresh
    mmap); our local cluster's workers run with ``WORKER_MALLOC_ENV`` instead, before and
    after a restart, and still on one thread each."""
    from vat.parallel import WORKER_MALLOC_ENV
    want = (WORKER_MALLOC_ENV["MALLOC_MMAP_THRESHOLD_"], WORKER_MALLOC_ENV["MALLOC_TRIM_THRESHOLD_"], "1")
    assert want[1] != "65536"
    assert two_workers.map(_malloc_env, [(0,), (1,)]) == [want, want]
    two_workers.forget()
    assert two_workers.map(_malloc_env, [(0,), (1,)]) == [want, want]  # on the restarted workers


def test_forget_drops_what_the_workers_built(two_workers):
    assert two_workers.map(_cached, [(k,) for k in range(8)]) == list(range(8))
    assert sum(two_workers.client.run(_cache_size).values()) >= 8
    two_workers.forget()
    assert two_workers.n == 2  # the next stage's first call restarts them
    assert sum(two_workers.client.run(_cache_size).values()) == 0


def test_forget_restarts_our_own_workers_and_only_clears_a_cluster_we_joined():
    """Between stages our local cluster's workers are fresh processes (all a stage took
    from the system goes back); the workers of a cluster reached by ``--scheduler`` are
    someone else's: they keep running and only drop vat's cache."""
    own = Workers(2, log=lambda *a: None)
    try:
        assert own.n == 2  # started
        before = set(own.client.run(os.getpid).values())
        own.forget()
        assert set(own.client.run(os.getpid).values()) == before  # not yet: a stage with no tasks pays no restart
        assert own.map(_square, [(k,) for k in range(6)]) == [k * k for k in range(6)]
        after = set(own.client.run(os.getpid).values())
        assert len(before) == len(after) == 2 and not before & after
        own.forget()
        own.forget()  # two stages without tasks in a row: still one restart, at the next task
        assert set(own.client.run(os.getpid).values()) == after
        assert own.map(_pid, [(0,)]) and not set(own.client.run(os.getpid).values()) & after
    finally:
        own.close()
    cluster = dd.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0")
    joined = Workers(scheduler=cluster.scheduler_address, log=lambda *a: None)
    try:
        assert joined.map(_cached, [(k,) for k in range(3)]) == [0, 1, 2]
        before = set(joined.client.run(os.getpid).values())
        joined.forget()
        assert set(joined.client.run(os.getpid).values()) == before
        assert sum(joined.client.run(_cache_size).values()) == 0
    finally:
        joined.close()
        cluster.close()


def _restart_that_times_out(*args, **kwargs):
    raise TimeoutError("Waited for 2 worker(s) to reconnect after restarting but, after 60s, only 0 have returned")


def test_a_restart_that_fails_or_loses_a_worker_gives_the_next_stage_a_new_cluster():
    """A restart between stages that raises, or that brings back fewer workers than asked
    for, is not trusted: the cluster is closed with one line, and the next stage's tasks run
    on a new cluster of the full size instead of waiting on a broken one."""
    lines = []
    w = Workers(2, log=lines.append)
    try:
        assert w.map(_square, [(k,) for k in range(4)]) == [0, 1, 4, 9]
        old = w.client.scheduler.address
        w.client.restart = _restart_that_times_out
        w.forget()
        assert w.map(_square, [(k,) for k in range(6)]) == [k * k for k in range(6)]
        assert any("restarting the workers between stages failed (TimeoutError" in x for x in lines)
        assert w.client.scheduler.address != old and w.n == 2

        lines.clear()
        client, real_restart = w.client, w.client.restart

        def restart_that_loses_one(**kw):
            real_restart(**kw)
            client.retire_workers(workers=list(client.scheduler_info()["workers"])[:1], close_workers=True)

        client.restart = restart_that_loses_one
        w.forget()
        assert w.map(_square, [(k,) for k in range(3)]) == [0, 1, 4] and w.n == 2
        assert any("1 of 2 workers came back" in x for x in lines) and w.client is not client
    finally:
        w.close()


def test_a_restart_whose_workers_run_no_task_gives_the_next_stage_a_new_cluster(monkeypatch):
    """Workers that are back after a restart but do not run a first task within
    ``RESTART_TIMEOUT_S`` (here the check's task is made to hang) fail the restart: the
    cluster is closed with one line and the next stage runs on a new one."""
    from vat import parallel
    monkeypatch.setattr(parallel, "RESTART_TIMEOUT_S", 3.0)
    lines = []
    w = Workers(1, log=lines.append)
    try:
        assert w.map(_square, [(2,)]) == [4]
        old, client = w.client.scheduler.address, w.client
        real_submit = client.submit
        client.submit = lambda fn, *a, **kw: real_submit(time.sleep, 30, pure=False)  # a task that does not come back
        w.forget()
        assert w.map(_square, [(k,) for k in range(3)]) == [0, 1, 4] and w.client.scheduler.address != old
        assert any("restarting the workers between stages failed (TimeoutError" in x for x in lines)
    finally:
        w.close()


def test_a_local_cluster_left_with_no_worker_stops_the_stage_with_one_line(monkeypatch):
    """Tasks do not wait for ever on a cluster whose workers are all gone: after the
    no-workers timeout the stage stops with one line naming it."""
    from vat import parallel
    monkeypatch.setattr(parallel, "NO_WORKERS_TIMEOUT_S", 2.0)
    w = Workers(1, log=lambda *a: None)
    try:
        assert w.n == 1
        w._cluster.scale(0)
        t0 = time.time()
        while w.client.scheduler_info()["workers"] and time.time() - t0 < 30:
            time.sleep(0.1)
        t0 = time.time()
        with pytest.raises(VatError, match="no Dask worker was alive for 2 s") as e:
            w.map(_square, [(1,)], label="tracks")
        assert str(e.value).startswith("tracks") and time.time() - t0 < 30
    finally:
        w.close()


def test_chunks_keep_order_and_cover_everything():
    seq = list(range(23))
    for n in (1, 2, 5, 23, 40):
        parts = chunks(seq, n)
        assert sum(parts, []) == seq and len(parts) == min(n, 23)
        assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_map_gives_results_in_order_on_two_worker_processes(two_workers):
    items = [(k,) for k in range(40)]
    assert two_workers.map(_square, items) == [k * k for k in range(40)]
    assert two_workers.map(_square, items) == Workers.here().map(_square, items)
    pids = set(two_workers.map(_pid, [(k,) for k in range(20)]))
    assert os.getpid() not in pids and len(pids) >= 1 and two_workers.n == 2


def test_a_task_error_crosses_as_the_same_one_line_error(two_workers):
    with pytest.raises(VatError, match="item 3: refused"):
        two_workers.map(_fail, [(k,) for k in range(6)])


def test_a_killed_worker_is_replaced_and_its_task_run_again(two_workers, tmp_path):
    marker = str(tmp_path / "killed")
    out = two_workers.map(_die_once, [(marker, k) for k in range(10)])
    assert out == [k + 100 for k in range(10)] and Path(marker).exists()


def test_a_task_that_keeps_killing_workers_stops_with_one_line(tmp_path):
    import dask
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        w = Workers(2, log=lambda *a: None)
        try:
            with pytest.raises(VatError, match="killed its Dask worker") as e:
                w.map(_always_die, [(1,)], "test stage")
            assert "\n" not in str(e.value)
        finally:
            w.close()


def test_a_negative_worker_count_is_refused():
    with pytest.raises(VatError, match="parallel.workers"):
        Workers(-1)


def _cloud(path):
    from vat.io import read_cloud_ply
    return read_cloud_ply(path)


def test_one_worker_and_two_workers_make_the_same_survey(tiny_workspace, tmp_path):
    """The whole pipeline on the one-worker cluster vat starts and on a two-worker cluster
    started here and named by ``parallel.scheduler`` (as a remote one would be): every
    artifact the same (detections, tracks, tags, codes, models, inventory byte for byte;
    the points within bundle adjustment's float noise)."""
    import logging
    runs = {}
    with dd.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                         silence_logs=logging.ERROR) as cluster:
        for n, settings in ((1, ["parallel.workers=1"]), (2, [f"parallel.scheduler={cluster.scheduler_address}"])):
            ws = tmp_path / f"w{n}"
            ws.mkdir()
            (ws / "survey").symlink_to(tiny_workspace / "survey")
            logs = []
            report = pipeline.run(ws, load_config(overrides=settings), log=logs.append)
            assert all(report[s] == "ran" for s in pipeline.PIPELINE)
            assert any("1 worker processes" in line for line in logs) if n == 1 else \
                any("connected to the Dask scheduler" in line and "(2 workers)" in line for line in logs)
            runs[n] = ws
    a, b = runs[1], runs[2]
    for rel in ["detections", "tracks"]:
        for f in sorted((a / rel).glob("c*.*")):
            assert f.read_bytes() == (b / rel / f.name).read_bytes(), f
    for rel in ["tags.json", "codes.json", "models.json", "inventory.json"]:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ca, cb = _cloud(a / "clouds" / "all.ply"), _cloud(b / "clouds" / "all.ply")
    assert len(ca["xyz"]) > 100 and np.array_equal(ca["point3D_id"], cb["point3D_id"])
    assert np.array_equal(ca["rgb"], cb["rgb"])
    assert np.abs(ca["xyz"] - cb["xyz"]).max() < 1e-6
    assert json.loads((a / "inventory.json").read_text())["containers"]


def _lookup(table, k):
    return table[k], os.getpid()


def test_a_shared_object_reaches_every_task_once_sent(two_workers):
    table = {k: k * 10 for k in range(50)}
    shared = two_workers.share(table)
    out = two_workers.map(_lookup, [(shared, k) for k in range(12)], log=lambda *a: None)
    assert [v for v, _ in out] == [k * 10 for k in range(12)]
    assert os.getpid() not in {pid for _, pid in out}  # run in the workers, not here
    here = Workers.here(log=lambda *a: None)
    assert here.share(table) is table
    assert here.map(_lookup, [(table, 3)], log=lambda *a: None)[0][0] == 30


def test_triangulation_on_two_workers_gives_the_points_of_one_process(two_workers, monkeypatch):
    import importlib
    T = importlib.import_module("vat.reconstruct.triangulate")  # the package exports the function by that name
    from vat.config import ReconstructConfig
    from test_reconstruct import triangulation_toy
    images, comps, cams, rigid, centres = triangulation_toy()
    comps = comps * 4
    monkeypatch.setattr(T, "OBSERVATIONS_PER_TASK", 9)  # three tracks a task
    opts = {"tri_max_error_px": 4.0, "max_depth_m": 25.0}
    here = T.triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None)
    there = T.triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None,
                          workers=two_workers)
    assert len(here) == 8 and all((a[0] == b[0]).all() and (a[1] == b[1]).all() for a, b in zip(here, there))


def test_simulate_renders_the_same_survey_on_two_workers_as_on_one(tmp_path):
    from vat.simulate import simulate
    from vat.config import scene_path
    for n in (1, 2):
        simulate(scene_path("tiny"), tmp_path / f"w{n}", workers=n, log=lambda *a: None)
    files = sorted(p.relative_to(tmp_path / "w1") for p in (tmp_path / "w1").rglob("*") if p.is_file())
    assert len(files) > 30
    for f in files:
        assert (tmp_path / "w1" / f).read_bytes() == (tmp_path / "w2" / f).read_bytes(), f


def test_the_model_stage_on_two_workers_gives_the_models_of_one_process(two_workers):
    """Track clouds, group fits and size decisions as tasks on two worker processes: the
    same models as in this process, to the byte."""
    from test_model_size import _second_row
    from vat.config import ModelConfig
    from vat.model import build_models
    _, _, _, tracks = _second_row(np.random.default_rng(6), "40ft", "20ft")
    here = build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None)
    there = build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None, workers=two_workers)
    assert len(here) == 2 and json.dumps(here) == json.dumps(there)


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS")) / 1024


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the resident size from /proc (Linux)")
def test_memory_a_stage_freed_goes_back_to_the_system():
    """Many small blocks freed below one still held stay resident in the heap until
    ``release_memory`` hands them back (what a worker keeps of a stage's OCR otherwise)."""
    import ctypes.util
    from vat.parallel import release_memory
    if not ctypes.util.find_library("c") or not hasattr(ctypes.CDLL(ctypes.util.find_library("c")), "malloc_trim"):
        pytest.skip("not glibc: no malloc_trim")
    blocks = [bytearray(b"x" * 2048) for _ in range(60_000)]  # ~120 MB of heap blocks (above pymalloc's 512 bytes)
    kept = blocks[-1]
    del blocks
    before = _rss_mb()
    release_memory()
    after = _rss_mb()
    assert len(kept) == 2048
    assert before - after > 60, (before, after)
