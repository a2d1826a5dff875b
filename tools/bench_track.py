"""Times the SORT tracker on a MOTChallenge detection file (default: TUD-Campus det.txt),
or both survey trackers (sort, ego) on a workspace.

    .venv/bin/python tools/bench_track.py [--det PATH] [--reps 7] [--preset sort]
    .venv/bin/python tools/bench_track.py --workspace WS [--noisy-truth-detections] [--reps 3]

Prints, per repetition and as the median over repetitions, the time per frame and per
detection of the tracking loop alone (detections already in memory, no file I/O), and
the time of ``track_mot_file`` end to end (read, track, write).  With ``--workspace``:
the median time per survey frame (all cameras) of ``track_workspace`` for ``sort`` and
``ego`` (loading the survey and detections, tracking, writing the tracks to a temporary
folder), on the workspace's detections or, with ``--noisy-truth-detections``, on the
stand-in detector of ``tools/compare_trackers.py``.  A benchmark, not a test.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vat.mot import read_mot  # noqa: E402
from vat.track import track_mot, track_mot_file  # noqa: E402

DEFAULT_DET = ROOT.parent / "shared" / "data" / "mot" / "TUD-Campus" / "det.txt"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--det", type=Path, default=DEFAULT_DET, help="MOTChallenge det.txt")
    ap.add_argument("--reps", type=int, default=7, help="repetitions (median is reported)")
    ap.add_argument("--preset", default="sort", help="tracking preset (default: sort)")
    ap.add_argument("--workspace", type=Path, help="time track_workspace (sort and ego) on this workspace")
    ap.add_argument("--noisy-truth-detections", action="store_true",
                    help="with --workspace and no detections/: the stand-in detector from truth")
    args = ap.parse_args(argv)
    if args.workspace:
        return bench_workspace(args.workspace, args.reps, args.noisy_truth_detections)
    if not args.det.is_file():
        print(f"bench_track: {args.det}: detection file not found", file=sys.stderr)
        return 1

    dets = read_mot(args.det)
    n_frames = int(dets[:, 0].max()) if len(dets) else 0
    n_dets = len(dets)
    print(f"{args.det}: {n_frames} frames, {n_dets} detections, preset {args.preset}, "
          f"{args.reps} repetitions")

    track_mot(dets, args.preset)  # warm-up: imports, first allocations
    loop, whole = [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tracks.txt"
        for rep in range(args.reps):
            t0 = time.perf_counter()
            rows = track_mot(dets, args.preset)
            t1 = time.perf_counter()
            track_mot_file(args.det, out, preset=args.preset)
            t2 = time.perf_counter()
            loop.append(t1 - t0)
            whole.append(t2 - t1)
            print(f"  rep {rep + 1}: tracking {1e3 * (t1 - t0) / n_frames:.3f} ms/frame, "
                  f"{1e6 * (t1 - t0) / n_dets:.1f} us/detection; "
                  f"with file I/O {1e3 * (t2 - t1) / n_frames:.3f} ms/frame")
    med, med_whole = statistics.median(loop), statistics.median(whole)
    print(f"median tracking: {1e3 * med / n_frames:.3f} ms/frame, "
          f"{1e6 * med / n_dets:.1f} us/detection, {n_frames / med:.0f} frames/s "
          f"({1e3 * med:.1f} ms for the sequence, {len(rows)} track boxes out)")
    print(f"median track_mot_file (read + track + write): {1e3 * med_whole / n_frames:.3f} ms/frame, "
          f"{1e3 * med_whole:.1f} ms for the sequence")
    return 0


def bench_workspace(ws: Path, reps: int, noisy_truth: bool) -> int:
    from vat.config import TrackConfig
    from vat.errors import VatError
    from vat.track import track_workspace
    sys.path.insert(0, str(ROOT / "tools"))
    from compare_trackers import noisy_truth_detections

    with tempfile.TemporaryDirectory() as tmp:
        det = ws / "detections"
        if not det.is_dir():
            if not noisy_truth:
                print(f"bench_track: {det}: no detections (pass --noisy-truth-detections)", file=sys.stderr)
                return 1
            det = Path(tmp) / "det"
            noisy_truth_detections(ws, det, seed=0)
            print(f"{ws}: noisy-truth detections (seed 0)")
        for tracker in ("sort", "ego"):
            times = []
            for _ in range(reps):
                try:
                    s = track_workspace(ws, TrackConfig(tracker=tracker), log=lambda *a: None,
                                        detections_dir=det, tracks_dir=Path(tmp) / tracker)
                except VatError as e:
                    print(f"bench_track: {e}", file=sys.stderr)
                    return 1
                times.append(s["ms_per_frame"])
            n_cams = len(s["cameras"])
            print(f"{tracker:4s}: median {statistics.median(times):.2f} ms per survey frame "
                  f"({n_cams} cameras, {statistics.median(times) / n_cams:.2f} ms per image), "
                  f"{s['frames']} frames, {sum(c['detections'] for c in s['cameras'].values())} detections, "
                  f"{reps} repetitions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
