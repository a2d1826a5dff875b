# vat defaults: the thesis parameters (vat/config.py says where each value comes from).
# Written by `python -m vat.config > configs/default.yaml`; a test keeps them equal.
undistort:
  # cv2.fisheye balance: 0 keeps only valid pixels (narrower view), 1 keeps the whole
  # fisheye view.
  balance: 0.0
  # Divisor of the new focal length (>1 widens the pinhole view).
  fov_scale: 1.0
detect:
  # ONNX detector; empty means the model shipped with vat.
  model: ''
  # Detector input (letterboxed square), thesis: EfficientDet-D1 at 640x640.
  input_size: 640
  # Thesis: detections with score >= 0.30 are kept.
  score_threshold: 0.3
  # Non-maximum suppression: of two boxes overlapping by more than this IoU the lower-scored
  # one is dropped (0.5: EfficientDet's and YOLO's default).
  nms_iou: 0.5
  # For a model trained elsewhere (e.g. a YOLO export): the class index that means
  # container; -1 reads it from the model's metadata or class names.
  container_class: -1
  # Run the detector on the raw ``fisheye`` image (measured better, docs/detection.md) or
  # the ``undistorted`` one (the thesis' way).
  image: fisheye
  # Extra passes over each image cut into an n x n grid of tiles overlapping by a quarter of
  # a tile, one pass per n listed (``[2, 3]``: 4 then 9 tiles), each tile letterboxed to the
  # model's input as a whole image is: a container a few pixels tall in the whole image (a
  # photo of a terminal's stacks or a ship's deck) reaches the model n times larger. A box a
  # tile's inner edge cuts is dropped (the whole image or the neighbouring tile holds it
  # whole), and every pass's boxes go through one NMS. Empty (the default): the whole image
  # only; each tile costs one more model run, and the ring cameras' containers fill much of
  # their views (docs/detection.md measures both).
  tiles: []
track:
  # ``sort`` (the paper's constant-velocity SORT) or ``ego`` (uses the known robot motion).
  tracker: ego
  # Thesis IoU_min: a detection matches a track only above this IoU.
  iou_min: 0.3
  # Thesis T_min: hits before a track is reported.
  min_hits: 3
  # Thesis T_lost: frames without a match before a track is deleted (SORT's paper: 1).
  max_age: 3
identify:
  # AprilTag family (thesis: tag36h11).
  family: tag36h11
  # Tag edge length in metres (the black square), thesis: 0.167 m.
  tag_size: 0.167
  # Track boxes are enlarged by this fraction before searching them for tags.
  box_margin: 0.1
  # Also read ISO 6346 codes (OCR, about a second per box; a track's largest boxes only).
  read_codes: true
  # OCR skips track boxes too small to hold a legible code: ISO 6346 marks are at least 100
  # mm high, 1/26 of a container's 2.59 m, so a box under 26 times this many pixels tall
  # (156 px) holds no mark this tall; boxes cut by the image's top or bottom edge are always
  # read. 0: read every box. (On the simulated thesis survey the smallest box a code was
  # read from was 196 px tall.)
  min_code_char_px: 6.0
reconstruct:
  # Lowe's ratio test (thesis NNDR 0.80).
  ratio: 0.8
  # Thesis: match across every three consecutive frames of a track.
  frame_window: 3
  # Thesis: keep matches within 5 px of the epipolar line from the known poses.
  epipolar_px: 5.0
  # Thesis minimum parallax 5 degrees (COLMAP's default is 1.5).
  min_tri_angle_deg: 5.0
  # What bundle adjustment refines besides the points, comma-separated: ``points``
  # (structure only), ``focal``, ``extra`` (intrinsics per camera), ``rig`` (the cameras'
  # mounting, sensor_from_rig), ``positions`` or ``poses`` (the frames, under position
  # priors from the survey); ``auto`` (default): ``focal,extra,rig,poses``, what measured
  # best under odometry and calibration error, unless rig.yaml declares the poses exact
  # (``pose_sigma_m: 0``, e.g. an imported Strecha set), then ``points``; see
  # docs/reconstruction.md.
  ba_refine: auto
  # Standard deviation (m, per axis) of the survey positions as priors when ``ba_refine``
  # frees positions or poses (rig.yaml's ``pose_sigma_m`` replaces it where it is given).
  ba_prior_sigma_m: 0.05
  # Track boxes are enlarged by this fraction on each side before SIFT, so features on a
  # container's edges survive a box a few pixels short (as ``identify.box_margin``).
  box_margin: 0.1
  # Crops larger than this (px) are downscaled for SIFT; 2000 keeps the Strecha sets' 3072
  # px images within SIFT's useful octaves (docs/reconstruction.md).
  max_crop_side: 2000
  # SIFT runs on the crops scaled by this (before ``max_crop_side``): 0.5 halves each side,
  # a quarter of the pixels; OpenCV's SIFT doubles its input for the first octave, so 0.5
  # still finds keypoints at the image's own resolution (docs/reconstruction.md measures
  # points and their accuracy against it).
  crop_scale: 1.0
  # SIFT's contrast threshold (OpenCV's ``contrastThreshold``, which it divides by its 3
  # scales per octave): OpenCV's own 0.04. COLMAP's SiftExtraction default is 0.02 in these
  # units (``peak_threshold`` 0.02 / 3): about twice the keypoints on a faint (overcast, far
  # or low-resolution) face, and more points on clutter too (docs/reconstruction.md measures
  # both).
  sift_contrast_threshold: 0.04
  # Strongest SIFT keypoints kept per crop (COLMAP's SiftExtraction default is 8192 per
  # whole image; a crop is a fraction of one).
  max_features: 4000
  # Extra pairs within a track, in track positions beyond ``frame_window``: wider baselines
  # for the 1:30 rule (0.40 m for a point 12 m away, thesis 3.4).
  far_offsets: [4, 8]
  # Views of track A matched against each view of a linked track B (another camera's or a
  # re-found track of the same container).
  cross_views: 2
  # Share of A's triangulated points that must project inside B's box to link A and B.
  cross_min_frac: 0.25
  # Viewing directions of two cross-track views must agree within this angle (SIFT's affine
  # tolerance is about 30-40 degrees, Lowe 2004).
  cross_max_angle_deg: 35.0
  # RANSAC reprojection threshold of the triangulation (COLMAP's default is 2 px).
  tri_max_error_px: 2.0
  # Scale of the Cauchy loss in bundle adjustment (COLMAP's default loss scale, 1 px).
  ba_loss_scale_px: 1.0
  # Bundle adjustment stops when an iteration lowers the cost by less than this share of it:
  # Ceres' own default (COLMAP sets 0, so every solve ran its full 50 or 100 iterations;
  # docs/reconstruction.md measures what the stop changes).
  ba_function_tolerance: 1.0e-06
  # Points whose mean reprojection error after bundle adjustment is larger are dropped (the
  # thesis' homography filter's 3 px).
  max_error_px: 3.0
  # Points farther than this from every camera that sees them are dropped: at 80 m a
  # container is 25 px long in a ring camera, past what the tracks hold.
  max_depth_m: 80.0
  # Drop a point's assignment to a track when it lies clearly in front of that track's
  # container face (a car before it, thesis' DM failure; docs/reconstruction.md).
  occluder_filter: true
  # A point nearer than its track's dominant face by this share of its range counts as an
  # occluder (5 %: twice the spread of a face's points measured on the simulated surveys).
  occluder_rel_tol: 0.05
  # Pose refinement: frames observing fewer points stay constant (a pose from fewer is not
  # better than the robot's odometry).
  ba_min_frame_obs: 30
  # Intrinsics refinement: cameras with fewer observations stay constant.
  ba_min_camera_obs: 200
  # A refining bundle adjustment that turns a frame more than this is rejected (the roll
  # flip about a straight route, DESIGN: pose-prior BA was seen to flip the scene).
  ba_max_rotation_change_deg: 3.0
  # ... or that moves a camera centre more than this (20 times ``ba_prior_sigma_m``).
  ba_max_position_change_m: 1.0
  # The rig's reference camera in the COLMAP model (the forward camera; the first camera
  # when the rig has no c2).
  ref_sensor: c2
model:
  # Model shape: ``cuboid`` (yaw-oriented, ISO size priors) or ``sphere`` (the thesis'
  # RANSAC sphere).
  kind: cuboid
  # Thesis: smallest sphere radius (m) a container model may have.
  sphere_r_min: 1.0
  # Thesis: largest sphere radius (m).
  sphere_r_max: 1.8
  # Thesis: RANSAC inliers a sphere needs.
  sphere_min_inliers: 20
  # Thesis: merge spheres while P = V_intersection / min(V1, V2) > 0.20.
  merge_overlap: 0.2
  # Points a cuboid needs (the thesis' minimum of 20 inliers for a sphere); smaller track
  # clouds join the container whose footprint holds them.
  cuboid_min_points: 20
  # Median distance (m) of the points to the fitted box's surface above which the fit is
  # rejected as not a container.
  cuboid_max_residual: 0.15
evaluate:
  # A model belongs to a true container when its centre lies within this distance of the
  # container's footprint.
  match_gate_m: 1.5
  # LAGT: the true tag must lie inside the model, grown by this much.
  tag_tolerance_m: 0.5
parallel:
  # Dask worker processes of the local cluster ``vat run`` starts (0: one per core; 1: one,
  # the baseline of the speed-up). Results do not depend on it.
  workers: 0
  # Address of a running Dask scheduler (``tcp://HOST:PORT``) to send the tasks to instead
  # of a local cluster; its workers must see the workspace at the same path.
  scheduler: ''
