"""vat's configuration, in one typed place.  The defaults are the thesis' values
(``configs/default.yaml`` writes them out); a preset YAML overrides any subset, and the
command line's ``--set section.key=value`` overrides that."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .errors import VatError
from .io import read_yaml


@dataclass
class UndistortConfig:
    balance: float = 0.0
    """cv2.fisheye balance: 0 keeps only valid pixels (narrower view), 1 keeps the whole fisheye view."""
    fov_scale: float = 1.0
    """Divisor of the new focal length (>1 widens the pinhole view)."""


@dataclass
class DetectConfig:
    model: str = ""
    """ONNX detector; empty means the model shipped with vat."""
    input_size: int = 640
    """Detector input (letterboxed square), thesis: EfficientDet-D1 at 640x640."""
    score_threshold: float = 0.30
    """Thesis: detections with score >= 0.30 are kept."""
    nms_iou: float = 0.5
    """Non-maximum suppression: of two boxes overlapping by more than this IoU the lower-scored
    one is dropped (0.5: EfficientDet's and YOLO's default)."""
    container_class: int = -1
    """For a model trained elsewhere (e.g. a YOLO export): the class index that means
    container; -1 reads it from the model's metadata or class names."""
    image: str = "fisheye"
    """Run the detector on the raw ``fisheye`` image (measured better, docs/detection.md) or
    the ``undistorted`` one (the thesis' way)."""
    tiles: list = field(default_factory=list)
    """Extra passes over each image cut into an n x n grid of tiles overlapping by a quarter
    of a tile, one pass per n listed (``[2, 3]``: 4 then 9 tiles), each tile letterboxed to
    the model's input as a whole image is: a container a few pixels tall in the whole image
    (a photo of a terminal's stacks or a ship's deck) reaches the model n times larger.  A
    box a tile's inner edge cuts is dropped (the whole image or the neighbouring tile holds
    it whole), and every pass's boxes go through one NMS.  Empty (the default): the whole
    image only; each tile costs one more model run, and the ring cameras' containers fill
    much of their views (docs/detection.md measures both)."""


@dataclass
class TrackConfig:
    tracker: str = "ego"
    """``sort`` (the paper's constant-velocity SORT) or ``ego`` (uses the known robot motion)."""
    iou_min: float = 0.30
    """Thesis IoU_min: a detection matches a track only above this IoU."""
    min_hits: int = 3
    """Thesis T_min: hits before a track is reported."""
    max_age: int = 3
    """Thesis T_lost: frames without a match before a track is deleted (SORT's paper: 1)."""


@dataclass
class IdentifyConfig:
    family: str = "tag36h11"
    """AprilTag family (thesis: tag36h11)."""
    tag_size: float = 0.167
    """Tag edge length in metres (the black square), thesis: 0.167 m."""
    box_margin: float = 0.10
    """Track boxes are enlarged by this fraction before searching them for tags."""
    read_codes: bool = True
    """Also read ISO 6346 codes (OCR, about a second per box; a track's largest boxes only)."""
    min_code_char_px: float = 6.0
    """OCR skips track boxes too small to hold a legible code: ISO 6346 marks are at least
    100 mm high, 1/26 of a container's 2.59 m, so a box under 26 times this many pixels
    tall (156 px) holds no mark this tall; boxes cut by the image's top or bottom edge are
    always read. 0: read every box. (On the simulated thesis survey the smallest box a
    code was read from was 196 px tall.)"""


@dataclass
class ReconstructConfig:
    ratio: float = 0.80
    """Lowe's ratio test (thesis NNDR 0.80)."""
    frame_window: int = 3
    """Thesis: match across every three consecutive frames of a track."""
    epipolar_px: float = 5.0
    """Thesis: keep matches within 5 px of the epipolar line from the known poses."""
    min_tri_angle_deg: float = 5.0
    """Thesis minimum parallax 5 degrees (COLMAP's default is 1.5)."""
    ba_refine: str = "auto"
    """What bundle adjustment refines besides the points, comma-separated: ``points`` (structure
    only), ``focal``, ``extra`` (intrinsics per camera), ``rig`` (the cameras' mounting,
    sensor_from_rig), ``positions`` or ``poses`` (the frames, under position priors from the
    survey); ``auto`` (default): ``focal,extra,rig,poses``, what measured best under
    odometry and calibration error, unless rig.yaml declares the poses exact
    (``pose_sigma_m: 0``, e.g. an imported Strecha set), then ``points``; see
    docs/reconstruction.md."""
    ba_prior_sigma_m: float = 0.05
    """Standard deviation (m, per axis) of the survey positions as priors when ``ba_refine``
    frees positions or poses (rig.yaml's ``pose_sigma_m`` replaces it where it is given)."""
    box_margin: float = 0.10
    """Track boxes are enlarged by this fraction on each side before SIFT, so features on a
    container's edges survive a box a few pixels short (as ``identify.box_margin``)."""
    max_crop_side: int = 2000
    """Crops larger than this (px) are downscaled for SIFT; 2000 keeps the Strecha sets'
    3072 px images within SIFT's useful octaves (docs/reconstruction.md)."""
    crop_scale: float = 1.0
    """SIFT runs on the crops scaled by this (before ``max_crop_side``): 0.5 halves each
    side, a quarter of the pixels; OpenCV's SIFT doubles its input for the first octave, so
    0.5 still finds keypoints at the image's own resolution (docs/reconstruction.md
    measures points and their accuracy against it)."""
    sift_contrast_threshold: float = 0.04
    """SIFT's contrast threshold (OpenCV's ``contrastThreshold``, which it divides by its 3
    scales per octave): OpenCV's own 0.04. COLMAP's SiftExtraction default is 0.02 in these
    units (``peak_threshold`` 0.02 / 3): about twice the keypoints on a faint (overcast, far
    or low-resolution) face, and more points on clutter too (docs/reconstruction.md
    measures both)."""
    max_features: int = 4000
    """Strongest SIFT keypoints kept per crop (COLMAP's SiftExtraction default is 8192 per
    whole image; a crop is a fraction of one)."""
    far_offsets: list = field(default_factory=lambda: [4, 8])
    """Extra pairs within a track, in track positions beyond ``frame_window``: wider
    baselines for the 1:30 rule (0.40 m for a point 12 m away, thesis 3.4)."""
    cross_views: int = 2
    """Views of track A matched against each view of a linked track B (another camera's or a
    re-found track of the same container)."""
    cross_min_frac: float = 0.25
    """Share of A's triangulated points that must project inside B's box to link A and B."""
    cross_max_angle_deg: float = 35.0
    """Viewing directions of two cross-track views must agree within this angle (SIFT's
    affine tolerance is about 30-40 degrees, Lowe 2004)."""
    tri_max_error_px: float = 2.0
    """RANSAC reprojection threshold of the triangulation (COLMAP's default is 2 px)."""
    ba_loss_scale_px: float = 1.0
    """Scale of the Cauchy loss in bundle adjustment (COLMAP's default loss scale, 1 px)."""
    ba_function_tolerance: float = 1e-6
    """Bundle adjustment stops when an iteration lowers the cost by less than this share of
    it: Ceres' own default (COLMAP sets 0, so every solve ran its full 50 or 100
    iterations; docs/reconstruction.md measures what the stop changes)."""
    max_error_px: float = 3.0
    """Points whose mean reprojection error after bundle adjustment is larger are dropped
    (the thesis' homography filter's 3 px)."""
    max_depth_m: float = 80.0
    """Points farther than this from every camera that sees them are dropped: at 80 m a
    container is 25 px long in a ring camera, past what the tracks hold."""
    occluder_filter: bool = True
    """Drop a point's assignment to a track when it lies clearly in front of that track's
    container face (a car before it, thesis' DM failure; docs/reconstruction.md)."""
    occluder_rel_tol: float = 0.05
    """A point nearer than its track's dominant face by this share of its range counts as an
    occluder (5 %: twice the spread of a face's points measured on the simulated surveys)."""
    ba_min_frame_obs: int = 30
    """Pose refinement: frames observing fewer points stay constant (a pose from fewer is
    not better than the robot's odometry)."""
    ba_min_camera_obs: int = 200
    """Intrinsics refinement: cameras with fewer observations stay constant."""
    ba_max_rotation_change_deg: float = 3.0
    """A refining bundle adjustment that turns a frame more than this is rejected (the roll
    flip about a straight route, DESIGN: pose-prior BA was seen to flip the scene)."""
    ba_max_position_change_m: float = 1.0
    """... or that moves a camera centre more than this (20 times ``ba_prior_sigma_m``)."""
    ref_sensor: str = "c2"
    """The rig's reference camera in the COLMAP model (the forward camera; the first camera
    when the rig has no c2)."""


@dataclass
class ModelConfig:
    kind: str = "cuboid"
    """Model shape: ``cuboid`` (yaw-oriented, ISO size priors) or ``sphere`` (the thesis' RANSAC sphere)."""
    sphere_r_min: float = 1.0
    """Thesis: smallest sphere radius (m) a container model may have."""
    sphere_r_max: float = 1.8
    """Thesis: largest sphere radius (m)."""
    sphere_min_inliers: int = 20
    """Thesis: RANSAC inliers a sphere needs."""
    merge_overlap: float = 0.20
    """Thesis: merge spheres while P = V_intersection / min(V1, V2) > 0.20."""
    cuboid_min_points: int = 20
    """Points a cuboid needs (the thesis' minimum of 20 inliers for a sphere); smaller
    track clouds join the container whose footprint holds them."""
    cuboid_max_residual: float = 0.15
    """Median distance (m) of the points to the fitted box's surface above which the fit
    is rejected as not a container."""


@dataclass
class EvaluateConfig:
    match_gate_m: float = 1.5
    """A model belongs to a true container when its centre lies within this distance of the
    container's footprint."""
    tag_tolerance_m: float = 0.5
    """LAGT: the true tag must lie inside the model, grown by this much."""


@dataclass
class ParallelConfig:
    workers: int = 0
    """Dask worker processes of the local cluster ``vat run`` starts (0: one per core; 1:
    one, the baseline of the speed-up). Results do not depend on it."""
    scheduler: str = ""
    """Address of a running Dask scheduler (``tcp://HOST:PORT``) to send the tasks to instead
    of a local cluster; its workers must see the workspace at the same path."""


@dataclass
class Config:
    undistort: UndistortConfig = field(default_factory=UndistortConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    reconstruct: ReconstructConfig = field(default_factory=ReconstructConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _apply(section_obj, section_name: str, values: dict, where: str):
    if not isinstance(values, dict):
        raise VatError(where, f"section '{section_name}' must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(section_obj)}
    for key, val in values.items():
        if key not in fields:
            raise VatError(where, f"unknown setting '{section_name}.{key}' (known: {', '.join(fields)})")
        typ = type(getattr(section_obj, key))
        try:
            if typ is bool and isinstance(val, str):
                val = val.lower() in ("1", "true", "yes", "on")
            if typ is list and not isinstance(val, (list, tuple)):
                raise TypeError
            setattr(section_obj, key, typ(val))
        except (TypeError, ValueError):
            raise VatError(where, f"setting '{section_name}.{key}' must be {typ.__name__}, got {val!r}") from None


def configs_dir() -> Path:
    """The presets and scenes: ``vat/configs`` in an installed wheel (package data), the
    checkout's top-level ``configs/`` otherwise."""
    here = Path(__file__).resolve().parent
    for d in (here / "configs", here.parent / "configs"):
        if (d / "default.yaml").is_file():
            return d
    raise VatError(here, "vat's configs/ folder is missing from this installation")


def presets() -> list[str]:
    """The preset names ``--config NAME`` accepts."""
    return sorted(p.stem for p in configs_dir().glob("*.yaml"))


def scene_path(name: str) -> Path:
    """A bundled scene (``configs/scenes/NAME.yaml``) or a scene file's path."""
    p = Path(name)
    if p.is_file() or p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        return p  # a path (the simulator names it if it is missing)
    p = configs_dir() / "scenes" / f"{name}.yaml"
    if not p.is_file():
        known = ", ".join(sorted(q.stem for q in (configs_dir() / "scenes").glob("*.yaml")))
        raise VatError(name, f"scene not found (give a scene YAML or a bundled name: {known})")
    return p


def default_yaml() -> str:
    """``configs/default.yaml``'s text: every setting's default under its docstring as a
    comment (a test keeps the file equal to this)."""
    import ast
    import inspect
    import textwrap
    lines = ["# vat defaults: the thesis parameters (vat/config.py says where each value comes from).",
             "# Written by `python -m vat.config > configs/default.yaml`; a test keeps them equal."]
    for sec in dataclasses.fields(Config):
        cls = sec.default_factory
        docs = {}
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
        body = tree.body[0].body
        for a, b in zip(body, body[1:]):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                docs[a.target.id] = " ".join(str(b.value.value).split())
        lines.append(f"{sec.name}:")
        for f in dataclasses.fields(cls):
            val = yaml.safe_dump({f.name: getattr(cls(), f.name)}, default_flow_style=True, width=1000).strip()[1:-1]
            lines += textwrap.wrap(docs.get(f.name, ""), 92, initial_indent="  # ", subsequent_indent="  # ")
            lines.append(f"  {val}")
    return "\n".join(lines) + "\n"


def load_config(preset: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then a preset (a name in ``configs/`` or a YAML path), then ``key=value``
    overrides such as ``track.tracker=sort``."""
    cfg = Config()
    if preset:
        p = Path(preset)
        if not p.is_file():
            p = configs_dir() / f"{preset}.yaml"
        if not p.is_file():
            raise VatError(preset, f"config preset not found (give a YAML path or one of: {', '.join(presets())})")
        doc = read_yaml(p, "config preset") or {}
        if not isinstance(doc, dict):
            raise VatError(p, f"a config preset is a mapping of sections (e.g. track: {{tracker: sort}}), "
                              f"not a {type(doc).__name__}")
        for sec, vals in doc.items():
            if sec not in {f.name for f in dataclasses.fields(Config)}:
                raise VatError(p, f"unknown config section '{sec}' (known: {', '.join(f.name for f in dataclasses.fields(Config))})")
            _apply(getattr(cfg, sec), sec, vals, str(p))
    for item in overrides or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise VatError("--set", f"expected section.key=value, got {item!r}")
        key, val = item.split("=", 1)
        sec, name = key.split(".", 1)
        if sec not in {f.name for f in dataclasses.fields(Config)}:
            raise VatError("--set", f"unknown config section '{sec}'")
        _apply(getattr(cfg, sec), sec, {name: yaml.safe_load(val)}, "--set")
    return cfg


if __name__ == "__main__":
    print(default_yaml(), end="")
