# SORT as its paper runs it (Bewley et al. 2016): constant-velocity Kalman boxes, no robot
# motion, a track deleted after one missed frame.  `vat track WS --preset sort` or
# `--config sort`.
track:
  tracker: sort
  iou_min: 0.3
  min_hits: 3
  max_age: 1
