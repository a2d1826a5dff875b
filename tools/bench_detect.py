"""Benchmark (not a test): detector latency per image and undistortion time per 1920x1080
image on this CPU.

    python tools/bench_detect.py [--model PATH [--model PATH ...]] [--runs 30] [--image survey.jpg] [--threads 1]

The shipped model has a fixed 448x448 input (its graph also runs the image at 384 and
320); for a 640x640 figure export a copy with dynamic input (``python
tools/train_detector.py export --name stage7 --size 0 --flip --out /tmp/dyn.onnx``; multi-scale
needs a fixed size) and pass ``--model /tmp/dyn.onnx`` (it then runs at
``DetectConfig.input_size``, 640).

Several ``--model`` run one after the other in the same process (side-by-side figures);
``--threads N`` pins onnxruntime to N intra-op threads (1: the "one core" figure; default:
onnxruntime's own choice, all cores).

Prints the median and 90th percentile of: the onnxruntime call alone on the model input,
the whole detector call on a 1920x1080 image (letterbox + model + decoding + NMS), the
one-off map building of cv2.fisheye.initUndistortRectifyMap, and the cached remap.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vat.config import DetectConfig, UndistortConfig  # noqa: E402
from vat.detect import Detector  # noqa: E402
from vat.simulate.route import spot_cam_rig  # noqa: E402
from vat.undistort import Undistorter, new_camera_matrix  # noqa: E402


def _stats(ts):
    ts = np.array(ts) * 1000
    return f"median {np.median(ts):7.1f} ms   p90 {np.percentile(ts, 90):7.1f} ms   (n={len(ts)})"


def _bench_model(model, a, img):
    det = Detector(DetectConfig(model=model))
    if a.threads:
        import onnxruntime as ort
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        opts.intra_op_num_threads = opts.inter_op_num_threads = a.threads
        det.session = ort.InferenceSession(str(det.path), sess_options=opts, providers=["CPUExecutionProvider"])
    blob = det.letterbox(np.zeros((640, 640, 3), np.uint8))[0]
    for _ in range(3):
        det.session.run(None, {det.input_name: blob})
    t_model = []
    for _ in range(a.runs):
        t = time.perf_counter()
        det.session.run(None, {det.input_name: blob})
        t_model.append(time.perf_counter() - t)
    t_call = []
    for _ in range(a.runs):
        t = time.perf_counter()
        det(img)
        t_call.append(time.perf_counter() - t)
    print(f"model: {det.path} ({det.path.stat().st_size / 1e6:.2f} MB), input {det.size[1]}x{det.size[0]}"
          f"{f', {a.threads} onnxruntime thread(s)' if a.threads else ''}")
    size = f"{det.size[1]}x{det.size[0]}"
    print(f"detector, onnxruntime run on {size}:{' ' * (16 - len(size))}{_stats(t_model)}")
    print(f"detector, whole call on a 1920x1080 image:   {_stats(t_call)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", default=None, help="ONNX model (repeatable; default: the shipped one)")
    ap.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0: its default)")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--image", help="a 1920x1080 fisheye image (default: synthetic)")
    a = ap.parse_args(argv)

    rng = np.random.default_rng(0)
    if a.image:
        img = cv2.imread(a.image)
        if img is None:
            raise SystemExit(f"{a.image}: cannot be read as an image")
    else:
        img = cv2.GaussianBlur(rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8), (0, 0), 2)

    for model in a.model or [""]:
        _bench_model(model, a, img)

    cam = spot_cam_rig(1.0)["c2"].camera
    t_maps = []
    for _ in range(3):
        u = Undistorter(cam, new_camera_matrix(cam, UndistortConfig()), cam.width, cam.height)
        t = time.perf_counter()
        u.maps
        t_maps.append(time.perf_counter() - t)
    u.image(img)
    t_remap = []
    for _ in range(a.runs):
        t = time.perf_counter()
        u.image(img)
        t_remap.append(time.perf_counter() - t)

    print(f"undistort, map building once per camera:     {_stats(t_maps)}")
    print(f"undistort, cached remap of 1920x1080:        {_stats(t_remap)}")


if __name__ == "__main__":
    main()
