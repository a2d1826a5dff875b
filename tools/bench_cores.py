"""Benchmark (not a test): how much two processes of the same single-threaded work get
done at once on this machine, against one alone.

    .venv/bin/python tools/bench_cores.py [--image survey.jpg] [--model vat/models/container_detector_448.onnx]

The pipeline's speed-up with two Dask workers can be no better than what the host gives two
processes of its kinds of work: SIFT on a box-sized crop (OpenCV, one thread; compute
bound) and the detector's onnxruntime session (one thread; it also leans on memory
bandwidth).  Each runs for a few seconds alone, then twice at the same time in two
processes; the figure is the throughput of the two against the one (2.00x: two full
cores).  Run it with nothing else on the machine.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _work(kind: str, n: int, image: str, model: str) -> float:
    import cv2
    import numpy as np
    cv2.setNumThreads(1)
    t = time.perf_counter()
    if kind == "sift":
        img = cv2.imread(image, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SystemExit(f"bench_cores: {image}: not an image")
        h, w = img.shape
        crop = img[h // 5:h * 4 // 5, w // 5:w * 4 // 5]
        sift = cv2.SIFT_create()
        t = time.perf_counter()
        for _ in range(n):
            sift.detectAndCompute(crop, None)
    else:
        import onnxruntime as ort
        o = ort.SessionOptions()
        o.intra_op_num_threads = o.inter_op_num_threads = 1
        sess = ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
        inp = sess.get_inputs()[0]
        shape = [d if isinstance(d, int) else 448 for d in inp.shape]
        x = np.random.default_rng(0).random(shape, dtype=np.float32)
        sess.run(None, {inp.name: x})
        t = time.perf_counter()
        for _ in range(n):
            sess.run(None, {inp.name: x})
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", default=str(ROOT / "workspaces" / "demo" / "survey" / "images" / "c2" / "000010.jpg"),
                    help="a survey image (its middle 60 %% is the SIFT crop)")
    ap.add_argument("--model", default=str(ROOT / "vat" / "models" / "container_detector_448.onnx"))
    ap.add_argument("--sift", type=int, default=40, help="SIFT calls per process")
    ap.add_argument("--onnx", type=int, default=80, help="detector runs per process")
    a = ap.parse_args(argv)
    if not Path(a.image).is_file():
        print(f"bench_cores: {a.image}: no such image (make demo makes it, or pass --image)", file=sys.stderr)
        return 2
    ctx = mp.get_context("spawn")
    for kind, n in (("sift", a.sift), ("onnx", a.onnx)):
        with ctx.Pool(2) as pool:
            one = pool.apply(_work, (kind, n, a.image, a.model))
            two = pool.starmap(_work, [(kind, n, a.image, a.model)] * 2)
        print(f"{kind}: one process {one:.2f} s for {n} calls; two at once {two[0]:.2f} / {two[1]:.2f} s; "
              f"throughput {2 * one / max(two):.2f}x one process's", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
