"""Benchmark: the whole survey, stage by stage, with peak memory.

    .venv/bin/python tools/bench_pipeline.py WORKSPACE [--copy-to DIR] [--repeat-frames 2]

Runs every available stage of ``vat run`` on a copy of WORKSPACE's survey (so the source
stays untouched), in a child process per stage, and prints the wall time and the peak
resident memory of each stage, the total, and images per second against the robot's
capture rate (1.7 FPS x 5 cameras = 8.5 images/s).  ``--repeat-frames 2`` first builds a
survey twice as long (the frames played again, later in time, the same poses) to show
how the cost grows with the survey's length (each repetition's images are symlinks under
their own names, ``r<k>_<name>``).
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CAPTURE_RATE = 1.7 * 5  # images per second the robot records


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


def run_stage(ws: Path, stage: str) -> tuple[float, float]:
    code = ("import resource; from vat.pipeline import run_stage;"
            f"run_stage({str(ws)!r}, {stage!r}, log=lambda *a: None);"
            "print('PEAK', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"stage {stage} failed:\n{r.stderr[-2000:]}")
    peak_kb = float(r.stdout.strip().splitlines()[-1].split()[1])
    return dt, peak_kb / 1024.0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspace")
    ap.add_argument("--copy-to", default="/tmp/vat-bench")
    ap.add_argument("--repeat-frames", type=int, default=1)
    args = ap.parse_args()
    from vat.pipeline import PIPELINE, STAGE_BY_NAME, stage_function
    from vat.survey import load_survey
    src = Path(args.workspace)
    dst = Path(args.copy_to)
    if dst.exists():
        shutil.rmtree(dst)
    if args.repeat_frames > 1:
        lengthen(src, dst, args.repeat_frames)
    else:
        (dst / "survey").parent.mkdir(parents=True, exist_ok=True)
        dst.mkdir(exist_ok=True)
        (dst / "survey").symlink_to((src / "survey").resolve())
    if (src / "truth").exists():
        (dst / "truth").symlink_to((src / "truth").resolve())
    survey = load_survey(dst, check_images=False)
    n = survey.n_images
    print(f"bench: {dst}: {len(survey.frames)} frames, {n} images")
    total = 0.0
    rows = []
    for st in (STAGE_BY_NAME[name] for name in PIPELINE):
        if stage_function(st) is None:
            print(f"  {st.name:<12} not available")
            continue
        dt, peak = run_stage(dst, st.name)
        total += dt
        rows.append({"stage": st.name, "seconds": round(dt, 2), "peak_mb": round(peak, 1),
                     "images_per_s": round(n / dt, 2)})
        print(f"  {st.name:<12} {dt:8.1f} s  {n / dt:7.2f} images/s  peak {peak:7.0f} MB")
    print(f"  {'total':<12} {total:8.1f} s  {n / total:7.2f} images/s  (the robot records {CAPTURE_RATE} images/s)")
    print(json.dumps({"images": n, "frames": len(survey.frames), "stages": rows, "total_s": round(total, 2)}))


if __name__ == "__main__":
    main()
