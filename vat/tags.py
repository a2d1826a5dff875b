"""AprilTag detection and tag poses: the identification stage's fiducial half.

Two detectors read the same tags:

* ``apriltag``: AprilTag 3 itself through ``pupil_apriltags`` (the thesis' detector);
* ``aruco``: OpenCV's ``cv2.aruco`` with its AprilTag dictionaries.

``backend="auto"`` picks ``apriltag``, the better of the two on real photos (higher
recall, corners within 0.14 px of the AprilTag reference; docs/identification.md has the
measurements and the commands that made them).

Conventions, the same for both backends:

* Pixel coordinates are OpenCV's: the centre of the top-left pixel is (0, 0).  The AprilTag
  library itself puts that centre at (0.5, 0.5); its corners are shifted by -0.5 px here so
  that they fit OpenCV intrinsics, undistortion and projection.
* Corners come in the AprilTag library's order ``p[0..3]``, which is the order of the
  object points ``(-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2), (-s/2, -s/2)`` in the tag frame
  below.  Seen on an upright printed tag, that is bottom-left, bottom-right, top-right,
  top-left: counter-clockwise in the image.
* The tag frame is AprilTag's: origin at the centre of the tag's black square, x to the
  right and y down on the upright tag, z into the tag (away from a camera that sees its
  face), metres.  ``tag_pose`` returns ``T_camera_tag``, the same pose that AprilTag's own
  ``estimate_tag_pose`` gives.  (OpenCV's aruco module instead puts y up and z out of the
  tag.)
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from .errors import VatError
from .images import list_images, read_image  # noqa: F401  (vat.codes reads folders through these too)
from .io import write_json

BACKENDS = ("auto", "apriltag", "aruco")
AUTO_BACKEND = "apriltag"
"""What ``backend="auto"`` means (measured, see docs/identification.md)."""


# Families each backend reads, AprilTag's with their cells across the square that the tag
# size measures (the outer black one; the white one for the reversed-border families):
# the families' ``width_at_border``.  cv2.aruco only has the classic AprilTag families.
_APRILTAG_CELLS = {"tag36h11": 8, "tag25h9": 7, "tag16h5": 6, "tagCircle21h7": 5, "tagCircle49h12": 5,
                   "tagCustom48h12": 6, "tagStandard41h12": 5, "tagStandard52h13": 6}
_APRILTAG_FAMILIES = tuple(_APRILTAG_CELLS)
_ARUCO_DICTS = {
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}
# cv2.aruco returns corners clockwise from the top-left of the marker as OpenCV 5.1 draws
# it; AprilTag's p[0..3] are those corners in this order (checked on real photos and on
# rendered markers by tests/test_tags.py, which fails if an OpenCV upgrade changes it).
_ARUCO_TO_APRILTAG = [1, 0, 3, 2]

# AprilTag 3 settings.  quad_decimate 1 (full resolution): at 2 it lost 13 of the 47 small
# tags of the reference photos.  refine_edges off: on, it lost one of the 47 and moved
# corners 0.5 px (median) from the reference, for a gain of 0.012 px RMS on rendered tags.
_APRILTAG_PARAMS = dict(quad_decimate=1.0, quad_sigma=0.0, refine_edges=0)
_APRILTAG_SHARPENING = 0.25  # the C library's default; see _AprilTagDetector
_APRILTAG_THREADS = 1  # box crops are small: threads cost more than they give

# cv2.aruco settings, measured on the reference photos (47 tags), on 145 photos without a
# tag (false positives) and on rendered tags (docs/identification.md):
#  * CONTOUR corner refinement: the worst corner 1.9 px from the reference, against
#    3.3 px for NONE and 4.8 px for SUBPIX (its window reaches past small tags' edges);
#  * errorCorrectionRate 0.8 (up to 4 of 36 bits): +4 small tags and no false positive;
#    1.0 found 2 more tags but also one false positive;
#  * finer adaptive-threshold scales and 8 px per cell with a 25 % cell margin when reading
#    bits: +3 small tags, at twice the time.
_ARUCO_PARAMS = dict(
    cornerRefinementMethod=cv2.aruco.CORNER_REFINE_CONTOUR,
    errorCorrectionRate=0.8,
    adaptiveThreshWinSizeMin=3,
    adaptiveThreshWinSizeMax=33,
    adaptiveThreshWinSizeStep=5,
    perspectiveRemovePixelPerCell=8,
    perspectiveRemoveIgnoredMarginPerCell=0.25,
)


# ----------------------------------------------------------------------------- detectors


def _apriltag_detector_class():
    import pupil_apriltags

    class _AprilTagDetector(pupil_apriltags.Detector):
        """pupil_apriltags' Detector with two fixes for its 1.0.4 bindings.

        * Its ``__del__`` frees the tag family before the detector, whose destructor still
          reads the family: a use-after-free that segfaulted (every time here when a
          detector that had read a real photo was freed, now and then at interpreter
          exit).  This one frees the detector first.
        * It stores ``decode_sharpening`` through ``int()``, so 0.25 becomes 0; with 0 one
          of the 47 reference tags is lost.  This one writes the double itself.
        """

        def __init__(self, family: str, sharpening: float, **params):
            super().__init__(families=family, **params)
            self.tag_detector_ptr.contents.decode_sharpening = float(sharpening)

        def __del__(self):
            ptr = getattr(self, "tag_detector_ptr", None)
            if ptr is None:
                return
            self.tag_detector_ptr = None
            self.libc.apriltag_detector_destroy.restype = None
            self.libc.apriltag_detector_destroy(ptr)
            for name, family_ptr in self.tag_families.items():
                destroy = getattr(self.libc, f"{name}_destroy")
                destroy.restype = None
                destroy(family_ptr)

    return _AprilTagDetector


_DETECTORS: dict[tuple[str, str], tuple[object, threading.Lock]] = {}
_DETECTORS_LOCK = threading.Lock()


def resolve_backend(backend: str, family: str) -> str:
    """The backend that will run (``auto`` resolved); VatError for an unknown backend or
    a family that backend cannot read."""
    if backend not in BACKENDS:
        raise VatError("backend", f"unknown tag detector backend {backend!r} (known: {', '.join(BACKENDS)})")
    if backend == "auto":
        backend = AUTO_BACKEND if family in _APRILTAG_FAMILIES else "aruco"
    known = _APRILTAG_FAMILIES if backend == "apriltag" else tuple(_ARUCO_DICTS)
    if family not in known:
        raise VatError("family", f"tag family {family!r} is not read by the {backend} backend (known: {', '.join(known)})")
    return backend


def tag_cells(family: str) -> int:
    """Cells across the square of a ``family`` tag that its size measures (tag36h11: 8, its
    6 x 6 data bits and the black border); VatError for a family vat does not read."""
    if family not in _APRILTAG_CELLS:
        raise VatError("family", f"unknown tag family {family!r} (known: {', '.join(_APRILTAG_CELLS)})")
    return _APRILTAG_CELLS[family]


def _detector(backend: str, family: str):
    """The cached detector and its lock (building one costs milliseconds; a survey asks
    for thousands of crops)."""
    key = (backend, family)
    with _DETECTORS_LOCK:
        if key not in _DETECTORS:
            if backend == "apriltag":
                det = _apriltag_detector_class()(family, _APRILTAG_SHARPENING,
                                                 nthreads=_APRILTAG_THREADS, **_APRILTAG_PARAMS)
            else:
                params = cv2.aruco.DetectorParameters()
                for name, value in _ARUCO_PARAMS.items():
                    setattr(params, name, value)
                dictionary = cv2.aruco.getPredefinedDictionary(_ARUCO_DICTS[family])
                det = cv2.aruco.ArucoDetector(dictionary, params)
            # Neither detector may run on two threads at once.
            _DETECTORS[key] = (det, threading.Lock())
        return _DETECTORS[key]


# ----------------------------------------------------------------------------- detection


def _as_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"tag detection needs an 8-bit image, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim != 2:
        raise ValueError(f"tag detection needs a grey (H, W) or BGR (H, W, 3) image, got shape {image.shape}")
    return np.ascontiguousarray(image)


def _diagonal_centre(corners: np.ndarray) -> np.ndarray:
    """Where the diagonals cross: the image of the tag centre under any homography."""
    p0, p1, p2, p3 = (np.append(c, 1.0) for c in corners)
    x = np.cross(np.cross(p0, p2), np.cross(p1, p3))
    return x[:2] / x[2] if abs(x[2]) > 1e-12 else corners.mean(axis=0)


def _aruco_quality(gray, corners_aruco, dictionary, marker_id):
    """(hamming, decision_margin) for a cv2.aruco detection, which reports neither.

    The bits are read again the way cv2.aruco reads them (the tag warped to 8 px per cell,
    Otsu threshold, a cell is white when most of its middle is), so ``hamming`` is the
    number of bits aruco corrected (read from the refined corners, so on steep, small
    tags it can exceed what aruco accepted from its unrefined ones).  ``decision_margin`` follows AprilTag's idea on
    aruco's grey levels: the smaller of the mean gaps of the white and of the black data
    cells to the threshold (0..127; not AprilTag's scale, which reads about twice as high).
    """
    n = dictionary.markerSize
    px = int(_ARUCO_PARAMS["perspectiveRemovePixelPerCell"])
    margin = int(round(_ARUCO_PARAMS["perspectiveRemoveIgnoredMarginPerCell"] * px))
    cells = n + 2
    size = cells * px
    # aruco's corners are the canonical image's TL, TR, BR, BL pixel corners.
    canon = np.float32([[-0.5, -0.5], [size - 0.5, -0.5], [size - 0.5, size - 0.5], [-0.5, size - 0.5]])
    H = cv2.getPerspectiveTransform(np.asarray(corners_aruco, dtype=np.float32), canon)
    warped = cv2.warpPerspective(gray, H, (size, size), flags=cv2.INTER_NEAREST)
    otsu, binary = cv2.threshold(warped, 125, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    dark, light = warped[warped <= otsu], warped[warped > otsu]
    # The margin is measured from halfway between the two classes (Otsu's threshold itself
    # sits on the dark class of a clean two-level image).
    threshold = (float(dark.mean()) + float(light.mean())) / 2 if dark.size and light.size else float(otsu)
    inner = slice(margin, px - margin)
    white_frac = (binary.reshape(cells, px, cells, px)[:, inner, :, inner] > 0).mean(axis=(1, 3))
    means = warped.reshape(cells, px, cells, px)[:, inner, :, inner].mean(axis=(1, 3))
    bits = (white_frac[1:-1, 1:-1] > 0.5).astype(np.uint8)
    hamming = int(dictionary.getDistanceToId(bits, int(marker_id), False))
    data = means[1:-1, 1:-1]
    on, off = data[bits == 1], data[bits == 0]
    gaps = [float((on - threshold).mean())] if on.size else []
    gaps += [float((threshold - off).mean())] if off.size else []
    return hamming, max(0.0, min(gaps)) if gaps else 0.0


def detect_tags(gray: np.ndarray, family: str = "tag36h11", backend: str = "auto") -> list[dict]:
    """Find the tags of one family in an image.

    ``gray``: (H, W) uint8, or (H, W, 3) BGR uint8 (converted).  Returns one dict per tag:

    * ``id`` (int), ``family`` (str), ``backend`` (the one that ran);
    * ``corners``: (4, 2) float64 pixels, OpenCV convention, AprilTag order (see the
      module docstring); ``center``: (2,) pixels, where the diagonals cross;
    * ``hamming``: bits corrected to decode it (AprilTag accepts up to 2);
    * ``decision_margin``: AprilTag's quality, the mean grey-level gap between the data
      bits and the threshold (larger is surer; under about 30 is often a false or a
      barely readable tag).  For ``aruco`` it is recomputed from the image on a grey-level
      scale about half AprilTag's (see ``_aruco_quality``).
    """
    backend = resolve_backend(backend, family)
    gray = _as_gray(gray)
    det, lock = _detector(backend, family)
    out = []
    if backend == "apriltag":
        with lock:
            found = det.detect(gray)
        for d in found:
            corners = np.asarray(d.corners, dtype=np.float64) - 0.5
            out.append(dict(id=int(d.tag_id), family=family, backend=backend, corners=corners,
                            center=np.asarray(d.center, dtype=np.float64) - 0.5,
                            hamming=int(d.hamming), decision_margin=float(d.decision_margin)))
    else:
        with lock:
            corner_list, ids, _ = det.detectMarkers(gray)
        if ids is None:
            return out
        dictionary = det.getDictionary()
        for c, marker_id in zip(corner_list, ids.ravel()):
            corners_aruco = np.asarray(c, dtype=np.float64).reshape(4, 2)
            hamming, margin = _aruco_quality(gray, corners_aruco, dictionary, marker_id)
            corners = corners_aruco[_ARUCO_TO_APRILTAG]
            out.append(dict(id=int(marker_id), family=family, backend=backend, corners=corners,
                            center=_diagonal_centre(corners), hamming=hamming, decision_margin=margin))
    out.sort(key=lambda t: (t["id"], float(t["center"][1]), float(t["center"][0])))
    return out


# ----------------------------------------------------------------------------- pose


def tag_object_points(tag_size: float) -> np.ndarray:
    """The tag's corners in the tag frame (metres), (4, 3), in AprilTag corner order; also
    the order that ``cv2.SOLVEPNP_IPPE_SQUARE`` requires."""
    h = tag_size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def tag_pose(corners, K, dist, tag_size: float, fisheye: bool = False) -> tuple[np.ndarray, float]:
    """The pose of a tag in the camera frame, from its four corners.

    ``corners``: (4, 2) pixels in the image the tag was found in (OpenCV convention,
    AprilTag order, as ``detect_tags`` returns them); ``K``: 3x3 intrinsics of that image;
    ``dist``: its distortion, OpenCV's plain model (k1, k2, p1, p2[, k3...]) or None, or
    with ``fisheye=True`` the four ``cv2.fisheye`` coefficients k1..k4 (the corners are
    then undistorted to normalized coordinates first and PnP runs with an identity K);
    ``tag_size``: edge of the black square, metres.

    Returns ``(T_camera_tag, reprojection_error_px)``: the 4x4 transform taking tag-frame
    points (x right, y down, z into the tag; metres) to the camera frame (x right, y down,
    z forward), and the RMS distance in pixels between the corners and the tag's corners
    reprojected through the same camera model.  Solved by ``cv2.SOLVEPNP_IPPE_SQUARE``.
    """
    img = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if img.shape != (4, 2) or not np.all(np.isfinite(img)):
        raise ValueError(f"tag_pose needs 4 finite (x, y) corners, got shape {np.shape(corners)}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    if not tag_size > 0:
        raise ValueError(f"tag_size must be positive metres, got {tag_size}")
    obj = tag_object_points(float(tag_size))
    if fisheye:
        D = np.zeros(4) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        if D.size != 4:
            raise ValueError(f"fisheye distortion needs 4 coefficients k1..k4, got {D.size}")
        normalized = cv2.fisheye.undistortPoints(img.reshape(-1, 1, 2), K, D).reshape(-1, 2)
        ok, rvec, tvec = cv2.solvePnP(obj, normalized, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if ok:
            proj, _ = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, D)
    else:
        D = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if ok:
            proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    if not ok:
        raise ValueError("cv2.solvePnP (IPPE_SQUARE) found no pose for these corners")
    T_camera_tag = np.eye(4)
    T_camera_tag[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_camera_tag[:3, 3] = tvec.ravel()
    err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return T_camera_tag, err


# ----------------------------------------------------------------------------- folders


def _tag_json(t: dict) -> dict:
    return {
        "id": t["id"],
        "corners": [[round(float(x), 3), round(float(y), 3)] for x, y in t["corners"]],
        "center": [round(float(v), 3) for v in t["center"]],
        "hamming": t["hamming"],
        "decision_margin": round(float(t["decision_margin"]), 2),
    }


def tags_on_images(images_dir, out_path, family: str = "tag36h11", backend: str = "auto") -> dict:
    """Detect tags in every jpg/png of a folder and write them to ``out_path`` (JSON,
    written atomically).

    The JSON (also returned): ``{"family", "backend" (the one that ran), "pixel_convention",
    "corner_order", "images": [{"file_name", "width", "height", "tags": [{"id", "corners"
    [[x, y] x 4], "center", "hamming", "decision_margin"}]}]}``.  An unreadable image or an
    empty folder raises VatError.
    """
    resolved = resolve_backend(backend, family)
    images = []
    for path in list_images(images_dir):
        gray = read_image(path, cv2.IMREAD_GRAYSCALE)
        tags = detect_tags(gray, family=family, backend=resolved)
        images.append({"file_name": path.name, "width": int(gray.shape[1]), "height": int(gray.shape[0]),
                       "tags": [_tag_json(t) for t in tags]})
    doc = {
        "family": family,
        "backend": resolved,
        "pixel_convention": "opencv: the centre of the top-left pixel is (0, 0)",
        "corner_order": "apriltag p[0..3]: tag-frame (-s/2,+s/2), (+s/2,+s/2), (+s/2,-s/2), (-s/2,-s/2); "
                        "x right, y down, z into the tag",
        "images": images,
    }
    write_json(out_path, doc)
    return doc
