# vat defaults: the thesis parameters (see vat/config.py for what each means).
undistort:
  balance: 0.0
  fov_scale: 1.0
detect:
  model: ''
  input_size: 640
  score_threshold: 0.3
  nms_iou: 0.5
  container_class: -1
  image: fisheye
track:
  tracker: ego
  iou_min: 0.3
  min_hits: 3
  max_age: 3
identify:
  family: tag36h11
  tag_size: 0.167
  box_margin: 0.1
  read_codes: true
  min_code_char_px: 6.0
reconstruct:
  ratio: 0.8
  frame_window: 3
  epipolar_px: 5.0
  min_tri_angle_deg: 5.0
  ba_refine: auto
  ba_prior_sigma_m: 0.05
model:
  kind: cuboid
  sphere_r_min: 1.0
  sphere_r_max: 1.8
  sphere_min_inliers: 20
  merge_overlap: 0.2
  cuboid_min_points: 20
  cuboid_max_residual: 0.15
evaluate:
  match_gate_m: 1.5
  tag_tolerance_m: 0.5
