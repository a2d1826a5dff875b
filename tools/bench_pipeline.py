"""Benchmark: the whole survey through ``vat run``, stage by stage, with peak memory.

    .venv/bin/python tools/bench_pipeline.py WORKSPACE [--workers 1,2] [--repeat-frames 2]

Runs ``vat run`` on a fresh copy of WORKSPACE's survey (the source stays untouched), one run
per worker count in ``--workers`` (a local Dask cluster of that many worker processes,
started once per run, as ``vat run`` does), in a child process, and prints per stage the
wall time, images per second and the peak resident memory of the run's processes together
(the ``vat`` process and its Dask workers, sampled every 0.1 s) and of the ``vat`` process
alone, and the CPU seconds the run's processes spent in the stage (user + system, each
process's counters read at every sample; what a worker spends in the last 0.1 s before it
exits is missed): per image, and as a share of what the machine's cores could give in the
stage's wall time (``cores busy``); then the whole run against the robot's capture rate
(1.7 FPS x 5 cameras = 8.5 images/s) and, for several worker counts, the speed-up.
``--repeat-frames 2`` also runs a survey twice as long (the frames played again, later in
time, the same poses) with the last worker count, to show how time and memory grow with
the survey's length (each repetition's images are symlinks under their own names,
``r<k>_<name>``).  Each run's own output is kept beside the copy (``COPY-w<N>.log``).
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CAPTURE_RATE = 1.7 * 5  # images per second the robot records
OUTSIDE = "outside the stages"  # CPU before the first stage, between stages, at the cluster's close


def lengthen(src: Path, dst: Path, times: int) -> None:
    """A survey ``times`` as long: the frames repeated, each repetition later in time and
    with its own image names (symlinks ``r<k>_<name>`` to the same files: stages refuse a
    survey that names one image twice)."""
    (dst / "survey").mkdir(parents=True)
    import yaml
    rig = yaml.safe_load((src / "survey" / "rig.yaml").read_text())
    rig["allow_outside_images"] = True  # the repetitions are links to the source survey's images
    (dst / "survey" / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    rows = list(csv.reader(open(src / "survey" / "frames.csv")))
    header, body = rows[0], rows[1:]
    t_col, f_col = header.index("timestamp"), header.index("frame")
    cam_cols = [i for i, h in enumerate(header) if h.startswith("c") and h[1:].isdigit()]
    span = float(body[-1][t_col]) - float(body[0][t_col]) + 1.0
    out = [header]
    for k in range(times):
        for r in body:
            r = list(r)
            r[f_col] = str(int(r[f_col]) + k * len(body))
            r[t_col] = f"{float(r[t_col]) + k * span:.6f}"
            for c in cam_cols:
                if r[c]:
                    rel = str(Path(r[c]).parent / f"r{k}_{Path(r[c]).name}")
                    link = dst / "survey" / rel
                    link.parent.mkdir(parents=True, exist_ok=True)
                    link.symlink_to((src / "survey" / r[c]).resolve())
                    r[c] = rel
            out.append(r)
    with open(dst / "survey" / "frames.csv", "w", newline="") as fh:
        csv.writer(fh).writerows(out)


def tree_sample(root, cpu_seen: dict) -> tuple[dict, float]:
    """One sample of a process tree (a ``psutil.Process`` and its descendants): the resident
    memory of each process (MB, by pid) and the CPU seconds (user + system) the tree spent
    since the last sample, with ``cpu_seen`` (pid -> CPU seconds at its last sample)
    updated; a process first seen counts all its CPU so far."""
    import psutil
    rss, cpu = {}, 0.0
    try:
        procs = [root] + root.children(recursive=True)
    except psutil.Error:
        return rss, cpu
    for p in procs:
        try:
            with p.oneshot():
                rss[p.pid] = p.memory_info().rss / 2**20
                t = p.cpu_times()
        except psutil.Error:
            continue
        now = t.user + t.system
        cpu += now - cpu_seen.get(p.pid, 0.0)
        cpu_seen[p.pid] = now
    return rss, cpu


def run_survey(ws: Path, workers: int, extra: list[str]) -> dict:
    """``vat run WS --workers N`` in a child process: per stage seconds (from its log) and
    peak memory (MB) of its process tree while the stage ran."""
    import psutil
    cmd = [sys.executable, "-m", "vat", "run", str(ws), "--workers", str(workers), *extra]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, bufsize=1)
    root = psutil.Process(proc.pid)
    peaks = {"tree": 0.0, "main": 0.0}
    stage_peak: dict[str, dict] = {}
    cpu_seen: dict[int, float] = {}  # pid -> its CPU seconds at the last sample
    stage_cpu: dict[str, float] = {}
    current = {"stage": None, "cpu": OUTSIDE}
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            rss, cpu = tree_sample(root, cpu_seen)
            tree, main = sum(rss.values()), rss.get(root.pid, 0.0)
            stage_cpu[current["cpu"]] = stage_cpu.get(current["cpu"], 0.0) + cpu
            st = current["stage"]
            if st:
                d = stage_peak.setdefault(st, {"tree": 0.0, "main": 0.0})
                d["tree"], d["main"] = max(d["tree"], tree), max(d["main"], main)
            peaks["tree"], peaks["main"] = max(peaks["tree"], tree), max(peaks["main"], main)
            stop.wait(0.1)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    seconds, lines = {}, []
    for line in proc.stdout:
        line = line.rstrip()
        lines.append(line)
        m = re.match(r"run: (\w+) \(.*\) \.\.\.$", line)
        if m:
            current["stage"] = current["cpu"] = m.group(1)
        m = re.match(r"run: (\w+) done in ([0-9.]+) s", line)
        if m:
            seconds[m.group(1)] = float(m.group(2))
            current["cpu"] = OUTSIDE
    proc.wait()
    wall = time.perf_counter() - t0
    stop.set()
    th.join()
    if proc.returncode != 0:
        raise SystemExit(f"vat run failed ({proc.returncode}):\n" + "\n".join(lines[-30:]))
    return {"workers": workers, "wall_s": round(wall, 2), "stages": seconds, "stage_peak_mb": stage_peak,
            "peak_mb": peaks, "stage_cpu_s": {k: round(v, 2) for k, v in stage_cpu.items()},
            "cpu_s": round(sum(stage_cpu.values()), 2), "log": lines}


def fresh_copy(src: Path, dst: Path, times: int) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    if times > 1:
        lengthen(src, dst, times)
    else:
        dst.mkdir(parents=True)
        (dst / "survey").symlink_to((src / "survey").resolve())
    if (src / "truth").exists():
        (dst / "truth").symlink_to((src / "truth").resolve())


def keep_log(res: dict, path: Path) -> None:
    """The run's own output (each stage's steps and their times) kept beside the copy."""
    path.write_text("\n".join(res["log"]) + "\n")
    print(f"  (the run's output: {path})")


def print_table(res: dict) -> None:
    from vat.parallel import default_workers  # one worker per core: the machine's cores
    n, w, cores = res["images"], res["workers"], default_workers()
    print(f"\n  workers {w}, {n} images: `vat run` {res['wall_s']:.1f} s wall "
          f"({n / res['wall_s']:.2f} images/s; the robot records {CAPTURE_RATE:g} images/s), "
          f"peak {res['peak_mb']['tree']:.0f} MB all processes, {res['peak_mb']['main']:.0f} MB the vat process; "
          f"{res['cpu_s']:.1f} CPU s ({1000 * res['cpu_s'] / n:.0f} ms per image; at {CAPTURE_RATE:g} images/s "
          f"{cores} cores give {1000 * cores / CAPTURE_RATE:.0f}; {res['stage_cpu_s'].get(OUTSIDE, 0):.1f} CPU s "
          "outside the stages)")
    print(f"  {'stage':<12} {'seconds':>8} {'images/s':>9} {'peak MB (all)':>14} {'peak MB (vat)':>14} {'workers':>8}"
          f" {'CPU s':>7} {'CPU ms/image':>13} {'cores busy':>11}")
    for st, sec in res["stages"].items():
        pk = res["stage_peak_mb"].get(st, {"tree": float("nan"), "main": float("nan")})
        cpu = res["stage_cpu_s"].get(st, float("nan"))
        print(f"  {st:<12} {sec:8.1f} {n / max(sec, 1e-9):9.1f} {pk['tree']:14.0f} {pk['main']:14.0f} "
              f"{w:>8} {cpu:7.1f} {1000 * cpu / n:13.0f} {cpu / max(sec * cores, 1e-9):10.0%}")
    sys.stdout.flush()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace")
    ap.add_argument("--copy-to", default="/tmp/vat-bench")
    ap.add_argument("--workers", default="2", help="comma-separated worker counts, one run each (e.g. 1,2)")
    ap.add_argument("--repeat-frames", type=int, default=1, help="also run a survey this many times as long")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="passed to vat run")
    args = ap.parse_args()
    from vat.survey import load_survey
    src, dst = Path(args.workspace), Path(args.copy_to)
    extra = sum((["--set", s] for s in args.set), [])
    counts = [int(w) for w in args.workers.split(",") if w.strip()]
    results = []
    for w in counts:
        fresh_copy(src, dst, 1)
        res = run_survey(dst, w, extra)
        keep_log(res, dst.with_name(f"{dst.name}-w{w}.log"))
        res["images"] = load_survey(dst, check_images=False).n_images
        print_table(res)
        results.append(res)
    for r in results[1:]:
        print(f"\n  speed-up, {r['workers']} workers against {results[0]['workers']}: "
              f"{results[0]['wall_s'] / r['wall_s']:.2f}x (whole run); CPU {r['cpu_s']:.1f} s against "
              f"{results[0]['cpu_s']:.1f} s ({r['cpu_s'] / results[0]['cpu_s'] - 1:+.0%})")
    if args.repeat_frames > 1:
        long = dst.with_name(dst.name + f"-x{args.repeat_frames}")
        fresh_copy(src, long, args.repeat_frames)
        res = run_survey(long, counts[-1], extra)
        keep_log(res, long.with_name(f"{long.name}-w{counts[-1]}.log"))
        res["images"], res["repeat_frames"] = load_survey(long, check_images=False).n_images, args.repeat_frames
        print_table(res)
        base = results[-1]
        print(f"\n  {args.repeat_frames}x the frames: {res['wall_s'] / base['wall_s']:.2f}x the time, "
              f"peak memory {res['peak_mb']['tree']:.0f} MB against {base['peak_mb']['tree']:.0f} MB (all processes)")
        results.append(res)
    print(json.dumps([{k: v for k, v in r.items() if k != "log"} for r in results]))


if __name__ == "__main__":
    main()
