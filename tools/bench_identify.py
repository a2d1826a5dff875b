"""Measure the identification stage: tag detectors and ISO 6346 code reading.

    python tools/bench_identify.py                # timings only (fast)
    python tools/bench_identify.py --accuracy     # + recall / corner / pose / OCR tables
    python tools/bench_identify.py --settings     # + the detector settings compared
    python tools/bench_identify.py --repeat 20

Timings: tag detection per box-sized crop (300x300, 600x600 and a whole 1920x1080 frame)
for each backend, and OCR per container-code box crop.  Accuracy (the numbers in
docs/identification.md): AprilTag reference photos (recall, corner error), rendered tags
(corner error), the rotation photos (pose angle errors), photos without tags (false
positives), and the gate photos (codes read exactly, wrong codes accepted).  Data come from
../shared/data (or --data).
"""
from __future__ import annotations

import argparse
import glob
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vat import codes as vcodes  # noqa: E402
from vat import tags as vtags  # noqa: E402
from vat.geometry import rotation_angle_deg  # noqa: E402
from vat.iso6346 import is_valid  # noqa: E402

BACKENDS = ("apriltag", "aruco")


def _ms(fn, repeat):
    fn()  # warm-up: caches, first-call allocations
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return 1000 * float(np.median(t))


# ----------------------------------------------------------------------------- tags


def reference_truth(txt: Path):
    """AprilTag test truth: ``id, (x y) x4`` per line, AprilTag pixel convention
    (pixel centres at +0.5), returned in OpenCV's (-0.5)."""
    out = []
    for line in txt.read_text().splitlines():
        nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(nums) == 9:
            out.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2) - 0.5))
    return out


def match_by_centre(truth, dets, gate_px=5.0):
    """Pairs (truth index, detection) matched greedily by centre distance."""
    pairs, used = [], set()
    for i, (_, c) in enumerate(truth):
        best = None
        for j, d in enumerate(dets):
            dist = np.linalg.norm(d["corners"].mean(0) - c.mean(0))
            if j not in used and dist < gate_px and (best is None or dist < best[0]):
                best = (dist, j)
        if best:
            used.add(best[1])
            pairs.append((i, dets[best[1]]))
    return pairs, len(dets) - len(used)


def tags_reference(data: Path):
    rows = []
    for backend in BACKENDS:
        found = total = extra = 0
        errs, times = [], []
        vtags.detect_tags(np.zeros((64, 64), np.uint8), backend=backend)  # build the detector first
        for jpg in sorted((data / "apriltag/apriltag-test").glob("*.jpg")):
            gray = cv2.imread(str(jpg), cv2.IMREAD_GRAYSCALE)
            truth = reference_truth(jpg.with_suffix(".txt"))
            t0 = time.perf_counter()
            dets = vtags.detect_tags(gray, backend=backend)
            times.append(time.perf_counter() - t0)
            pairs, n_extra = match_by_centre(truth, dets)
            extra += n_extra
            total += len(truth)
            for i, d in pairs:
                if d["id"] == truth[i][0]:
                    found += 1
                    errs.append(np.linalg.norm(d["corners"] - truth[i][1], axis=1).max())
        e = np.array(errs)
        rows.append((backend, f"{found}/{total}", f"{np.median(e):.3f}", f"{np.percentile(e, 95):.3f}",
                     f"{e.max():.3f}", str(extra), f"{1000 * np.mean(times):.1f}"))
    print("\nAprilTag reference photos (3 x 799x533, 47 tags): recall, worst-corner error per tag (px)")
    print("| backend | recall | median | p95 | max | extra detections | ms / photo |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")


def render_tag(rng, marker_id=7, size=400):
    """A tag36h11 marker warped by a random homography, blurred; returns (image, true
    corners in AprilTag order, OpenCV pixels)."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    n = 160
    marker = cv2.aruco.generateImageMarker(dictionary, marker_id, n, borderBits=1)
    src = np.full((n + 40, n + 40), 255, np.uint8)
    src[20:20 + n, 20:20 + n] = marker
    # Outer corners of the black square in the source, OpenCV convention, in AprilTag order
    # (OpenCV 5.1 draws the marker rotated 180 degrees from AprilTag's upright).
    square = np.array([[19.5 + n, 19.5], [19.5, 19.5], [19.5, 19.5 + n], [19.5 + n, 19.5 + n]])
    side = rng.uniform(25, 120)
    angle = rng.uniform(0, 2 * np.pi)
    centre = rng.uniform(0.35 * size, 0.65 * size, 2)
    # Counter-clockwise on screen (y down), like the source corners: no mirror image.
    dst = np.array([[np.cos(a), np.sin(a)] for a in angle - np.arange(4) * np.pi / 2]) * side / np.sqrt(2) + centre
    dst += rng.normal(0, 0.05 * side, (4, 2))  # perspective
    H = cv2.getPerspectiveTransform(square.astype(np.float32), dst.astype(np.float32))
    img = cv2.warpPerspective(src, H, (size, size), flags=cv2.INTER_LINEAR, borderValue=255)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return img, dst


def tags_rendered(n=40):
    print(f"\nRendered tags ({n} random homographies, 25..120 px, blur 0.7 px): corner error (px)")
    print("| backend | found | RMS | max |")
    print("|---|---|---|---|")
    for backend in BACKENDS:
        rng = np.random.default_rng(0)
        errs = []
        for _ in range(n):
            img, truth = render_tag(rng)
            d = vtags.detect_tags(img, backend=backend)
            if d:
                errs.append(np.linalg.norm(d[0]["corners"] - truth, axis=1))
        e = np.array(errs)
        print(f"| {backend} | {len(errs)}/{n} | {np.sqrt((e ** 2).mean()):.3f} | {e.max():.3f} |")


def rotation_angles(data: Path):
    import yaml

    d = data / "apriltag/pupil-rotation"
    info = yaml.safe_load((d / "test_info.yaml").read_text())["rotation_test"]
    K = np.array(info["K"], dtype=float).reshape(3, 3)
    print("\nRotation photos (tag 76, 0.065 m): relative rotation angle to the 0-degree photo minus the"
          " stated angle (degrees); RMS reprojection error of each pose (px)")
    angles = sorted(int(re.search(r"_(-?\d+)\.png$", p).group(1)) for p in glob.glob(str(d / "*.png")))
    print("| backend | " + " | ".join(str(a) for a in angles) + " |")
    print("|---|" + "---|" * len(angles))
    for backend in BACKENDS:
        poses = {}
        for a in angles:
            gray = cv2.imread(str(d / f"test_image_rotation_{a}.png"), cv2.IMREAD_GRAYSCALE)
            t = [x for x in vtags.detect_tags(gray, backend=backend) if x["id"] == 76]
            if t:
                poses[a] = vtags.tag_pose(t[0]["corners"], K, None, info["tag_size"])
        R0 = poses[0][0][:3, :3] if 0 in poses else None
        angle_cells, reproj_cells = [], []
        for a in angles:
            if a not in poses or R0 is None:
                angle_cells.append("missed")
                reproj_cells.append("-")
                continue
            err = rotation_angle_deg(R0.T @ poses[a][0][:3, :3]) - abs(a)
            angle_cells.append("ref" if a == 0 else f"{err:+.1f}")
            reproj_cells.append(f"{poses[a][1]:.2f}")
        print(f"| {backend} angle error | " + " | ".join(angle_cells) + " |")
        print(f"| {backend} reprojection | " + " | ".join(reproj_cells) + " |")
        if backend == "apriltag":
            noise = pose_noise(poses, K, info["tag_size"])
    print("\nOne pose's rotation error (degrees) when the fitted corners get Gaussian noise of the observed"
          " reprojection RMS (500 draws, apriltag poses)")
    print("| angle | " + " | ".join(str(a) for a in noise) + " |")
    print("|---|" + "---|" * len(noise))
    print("| median | " + " | ".join(f"{v[0]:.1f}" for v in noise.values()) + " |")
    print("| p95 | " + " | ".join(f"{v[1]:.1f}" for v in noise.values()) + " |")


def pose_noise(poses, K, tag_size, draws=500):
    """{angle: (median, p95)} rotation error of one pose re-estimated from its own
    reprojected corners plus noise at its RMS reprojection error."""
    rng = np.random.default_rng(1)
    obj = vtags.tag_object_points(tag_size)
    out = {}
    for a in sorted(poses):
        T, err = poses[a]
        proj = cv2.projectPoints(obj, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)[0].reshape(-1, 2)
        e = []
        for _ in range(draws):
            Tn, _ = vtags.tag_pose(proj + rng.normal(0, err / np.sqrt(2), (4, 2)), K, None, tag_size)
            e.append(rotation_angle_deg(T[:3, :3].T @ Tn[:3, :3]))
        out[a] = (float(np.median(e)), float(np.percentile(e, 95)))
    return out


def false_positives(data: Path):
    files = sorted(glob.glob(str(data / "iso6346/gate-photos/*/*.jpg")))
    files += sorted(glob.glob(str(data / "containers/yard-photos/train/*.jpg")))[:120]
    print(f"\nPhotos without tags ({len(files)}: gate photos + yard photos): tags reported")
    for backend in BACKENDS:
        n = sum(len(vtags.detect_tags(cv2.imread(f, cv2.IMREAD_GRAYSCALE), backend=backend)) for f in files)
        print(f"  {backend}: {n}")


def settings_sweep(data: Path):
    """The detector settings vat chose, against their alternatives (reference photos,
    rendered tags and tag-free photos)."""
    refs = [(cv2.imread(str(j), cv2.IMREAD_GRAYSCALE), reference_truth(j.with_suffix(".txt")))
            for j in sorted((data / "apriltag/apriltag-test").glob("*.jpg"))]
    negatives = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in
                 sorted(glob.glob(str(data / "iso6346/gate-photos/*/*.jpg")))
                 + sorted(glob.glob(str(data / "containers/yard-photos/train/*.jpg")))[:120]]

    def score(detect, negatives_too=False):
        found, worst = 0, []
        for gray, truth in refs:
            pairs, _ = match_by_centre(truth, detect(gray))
            for i, d in pairs:
                found += d["id"] == truth[i][0]
                worst.append(np.linalg.norm(d["corners"] - truth[i][1], axis=1).max())
        rng = np.random.default_rng(0)
        rendered = []
        for _ in range(40):
            img, corners = render_tag(rng)
            d = detect(img)
            if d:
                rendered.append(np.linalg.norm(d[0]["corners"] - corners, axis=1))
        fp = sum(len(detect(g)) for g in negatives) if negatives_too else "-"
        r = np.array(rendered)
        return (f"{found}/47", f"{np.median(worst):.3f}", f"{np.max(worst):.3f}",
                f"{np.sqrt((r ** 2).mean()):.3f}" if len(r) else "-", str(fp))

    print("\nAprilTag settings (reference photos: recall, worst-corner median / max px; rendered RMS px)")
    print("| quad_decimate | refine_edges | decode_sharpening | recall | median | max | rendered RMS | tag-free photos |")
    print("|---|---|---|---|---|---|---|---|")
    Det = vtags._apriltag_detector_class()
    for dec, ref, sharp in [(1.0, 0, 0.25), (1.0, 1, 0.25), (2.0, 0, 0.25), (2.0, 1, 0.25), (1.0, 0, 0.0)]:
        det = Det("tag36h11", sharp, nthreads=1, quad_decimate=dec, quad_sigma=0.0, refine_edges=ref)

        def detect(g, det=det):
            return [{"id": d.tag_id, "corners": d.corners - 0.5} for d in det.detect(g)]

        print(f"| {dec:g} | {ref} | {sharp} | " + " | ".join(score(detect, dec == 1.0 and ref == 0 and sharp)) + " |")

    print("\ncv2.aruco settings (same measures)")
    print("| settings | recall | median | max | rendered RMS | tag-free photos |")
    print("|---|---|---|---|---|---|")
    A = cv2.aruco
    variants = [
        ("defaults (no refinement)", {}),
        ("SUBPIX, window 5, relative 1.0", dict(cornerRefinementMethod=A.CORNER_REFINE_SUBPIX, cornerRefinementWinSize=5,
                                                relativeCornerRefinmentWinSize=1.0)),
        ("CONTOUR", dict(cornerRefinementMethod=A.CORNER_REFINE_CONTOUR)),
        ("APRILTAG", dict(cornerRefinementMethod=A.CORNER_REFINE_APRILTAG)),
        ("CONTOUR + errorCorrectionRate 0.8", dict(cornerRefinementMethod=A.CORNER_REFINE_CONTOUR, errorCorrectionRate=0.8)),
        ("CONTOUR + errorCorrectionRate 1.0", dict(cornerRefinementMethod=A.CORNER_REFINE_CONTOUR, errorCorrectionRate=1.0)),
        ("vat's (CONTOUR, 0.8, thresholds 3..33/5, 8 px/cell, margin 0.25)", dict(vtags._ARUCO_PARAMS)),
        ("vat's with errorCorrectionRate 1.0", dict(vtags._ARUCO_PARAMS, errorCorrectionRate=1.0)),
    ]
    dictionary = A.getPredefinedDictionary(A.DICT_APRILTAG_36h11)
    for name, params in variants:
        p = A.DetectorParameters()
        for k, v in params.items():
            setattr(p, k, v)
        det = A.ArucoDetector(dictionary, p)

        def detect(g, det=det):
            corners, ids, _ = det.detectMarkers(g)
            if ids is None:
                return []
            return [{"id": int(i), "corners": c.reshape(4, 2)[vtags._ARUCO_TO_APRILTAG]} for c, i in zip(corners, ids.ravel())]

        print(f"| {name} | " + " | ".join(score(detect, True)) + " |")


# ----------------------------------------------------------------------------- codes


def gate_labels(txt: Path):
    """(class, text, box) tokens of a gate-photos label file (lines may run together)."""
    toks = re.findall(r"(-?\d+)\s+(\S+)\s+(\d+)\s+(\d+)\s+(\d+)\s+(\d+)", txt.read_text())
    return [(int(c), t, tuple(int(v) for v in b)) for c, t, *b in toks]


# Two labels contradict their photos; what is painted is used instead (both fixes agree
# with the passage's other views).
LABEL_FIXES = {
    "1-125722001-OCR-LB-C02.jpg": ("SEGU6047895", "label WEGU6047895 fails its check digit; the photo shows SEGU 604789 5"),
    "1-142900001-OCR-LF-C01.jpg": ("HALU2089976", "serial labelled U089976; the photo shows 208997 6"),
}


def gate_truth(txt: Path):
    """The view's container code as labelled: its class-0 label, or the class-1 owner code
    joined with the class -1 serial (a letter O in the serial read as 0).  Returns
    (code or None, how)."""
    labels = gate_labels(txt)
    for c, t, _ in labels:
        if c == 0:
            return t, "class 0"
    owners = [t for c, t, _ in labels if c == 1 and re.fullmatch(r"[A-Z]{3}[UJZ]", t)]
    serials = [t.replace("O", "0") for c, t, _ in labels if c == -1 and re.fullmatch(r"[0-9O]{7}", t)]
    for o in owners:
        for s in serials:
            if is_valid(o + s):
                return o + s, "split labels"
    return None, "none"


def gate_views(data: Path):
    """[(jpg, true code, how, note)] for every gate photo, label fixes applied."""
    out = []
    for jpg in sorted(Path(p) for p in glob.glob(str(data / "iso6346/gate-photos/*/*.jpg"))):
        code, how = gate_truth(jpg.with_suffix(".txt"))
        note = ""
        if jpg.name in LABEL_FIXES:
            code, note = LABEL_FIXES[jpg.name]
            how += " (fixed)"
        out.append((jpg, code, how, note))
    return out


def code_box(jpg: Path):
    """The labelled code's box [x0, y0, x1, y1] (class 0, or owner and serial together)."""
    labels = gate_labels(jpg.with_suffix(".txt"))
    boxes = [b for c, _, b in labels if c == 0] or [b for c, t, b in labels if c in (1, -1) and not t.endswith("G1")]
    b = np.array(boxes)
    return [int(b[:, 0].min()), int(b[:, 1].min()), int(b[:, 2].max()), int(b[:, 3].max())]


def grown(box, how):
    """``tight``: the code box grown by a quarter of its size on each side; ``square``:
    grown by half its longer side on each side, about what a track's box of a container
    door or side holds."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    if how == "tight":
        return [x0 - w / 4, y0 - h / 4, x1 + w / 4, y1 + h / 4]
    m = max(w, h) / 2
    return [x0 - m, y0 - m, x1 + m, y1 + m]


def codes_accuracy(data: Path):
    views = gate_views(data)
    passages = {}
    for jpg, code, _, _ in views:
        passages.setdefault(jpg.parent.name, set()).add(code)
    rows, times = [], []
    n_exact = n_exact_first = n_class0 = n_class0_ok = 0
    accepted = other_container = 0
    wrong = []
    for jpg, code, how, note in views:
        img = vcodes.erase_overlay(cv2.imread(str(jpg)))
        t0 = time.perf_counter()
        got = [r["code"] for r in vcodes.read_codes(img)]
        times.append(time.perf_counter() - t0)
        looks, vcodes._SECOND_LOOKS = vcodes._SECOND_LOOKS, 0
        first = [r["code"] for r in vcodes.read_codes(img)]
        vcodes._SECOND_LOOKS = looks
        ok = code in got
        n_exact += ok
        n_exact_first += code in first
        if how == "class 0":
            n_class0 += 1
            n_class0_ok += ok
        for g in got:
            accepted += 1
            if g != code and g in passages[jpg.parent.name]:
                other_container += 1
            elif g != code:
                wrong.append((jpg.name, g))
        rows.append((jpg.name, code, how, ", ".join(got) or "-", "yes" if ok else "no",
                     "" if code in first else ("second look" if ok else ""), note))
    print("\nGate photos (overlay erased), full 1920x1080 frames")
    print("| photo | code | label | read | exact | found by | note |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(f"read exactly: {n_exact}/{len(views)} = {100 * n_exact / len(views):.1f} % "
          f"(first pass alone {n_exact_first}/{len(views)}; views with a valid class-0 label {n_class0_ok}/{n_class0})")
    print(f"accepted: {accepted} codes, {other_container} of another container of the same passage, "
          f"{len(wrong)} wrong {wrong}")
    print(f"OCR time per full frame: median {1000 * np.median(times):.0f} ms, max {1000 * np.max(times):.0f} ms")
    for how in ("tight", "square"):
        ok, bad, t = 0, [], []
        for jpg, code, _, _ in views:
            img = vcodes.erase_overlay(cv2.imread(str(jpg)))
            t0 = time.perf_counter()
            got = [r["code"] for r in vcodes.read_codes(img, roi=grown(code_box(jpg), how))]
            t.append(time.perf_counter() - t0)
            ok += code in got
            bad += [g for g in got if g not in passages[jpg.parent.name]]
        print(f"crops around the code ({how}): read exactly {ok}/{len(views)}, wrong {len(bad)}, "
              f"median {1000 * np.median(t):.0f} ms")


# ----------------------------------------------------------------------------- timing


def timings(data: Path, repeat: int):
    frames = sorted(glob.glob(str(data / "iso6346/gate-photos/*/*.jpg")))
    if not frames:
        print("no gate photos under", data)
        return
    tag_photo = cv2.imread(str(data / "apriltag/apriltag-test/34139872896_defdb2f8d9_c.jpg"), cv2.IMREAD_GRAYSCALE)
    frame = cv2.imread(frames[0], cv2.IMREAD_GRAYSCALE)
    crops = {
        "300x300 (container door)": frame[400:700, 800:1100],
        "600x600 (container door)": frame[250:850, 700:1300],
        "300x300 (10 tags)": cv2.resize(tag_photo[150:450, 250:550], (300, 300)),
        "600x600 (10 tags, 2x)": cv2.resize(tag_photo[150:450, 250:550], (600, 600)),
        "1920x1080 frame": frame,
    }
    print(f"\nTag detection time, median of {repeat} (ms)")
    print("| input | " + " | ".join(BACKENDS) + " |")
    print("|---|" + "---|" * len(BACKENDS))
    for name, img in crops.items():
        img = np.ascontiguousarray(img)
        cells = [f"{_ms(lambda img=img, b=b: vtags.detect_tags(img, backend=b), repeat):.1f}" for b in BACKENDS]
        print(f"| {name} | " + " | ".join(cells) + " |")

    print(f"\nOCR time per code crop (the code box grown by half its longer side), median of {max(3, repeat // 4)} (ms)")
    print("| photo | crop | ms | read |")
    print("|---|---|---|---|")
    for f in frames[:5]:
        jpg = Path(f)
        img = vcodes.erase_overlay(cv2.imread(f))
        x0, y0, x1, y1 = (int(round(v)) for v in grown(code_box(jpg), "square"))
        crop = np.ascontiguousarray(img[max(0, y0):y1, max(0, x0):x1])
        ms = _ms(lambda crop=crop: vcodes.read_codes(crop), max(3, repeat // 4))
        got = ",".join(r["code"] for r in vcodes.read_codes(crop)) or "-"
        print(f"| {jpg.name} | {crop.shape[1]}x{crop.shape[0]} | {ms:.0f} | {got} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--accuracy", action="store_true", help="also print the accuracy tables")
    ap.add_argument("--settings", action="store_true", help="also compare the detector settings (slow)")
    args = ap.parse_args(argv)
    data = Path(args.data)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads")
    timings(data, args.repeat)
    if args.settings:
        settings_sweep(data)
    if args.accuracy:
        tags_reference(data)
        tags_rendered()
        rotation_angles(data)
        false_positives(data)
        codes_accuracy(data)


if __name__ == "__main__":
    main()
