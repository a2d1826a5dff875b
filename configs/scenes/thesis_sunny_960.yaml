# The thesis' sunny survey (thesis_sunny.yaml: the same yard, route, capture and seed)
# with the ring cameras at 960x540 instead of 1920x1080 (issue #21's resolution target:
# LA 5/5, IDA 4/4, DM 0 should hold). The lens is the same, scaled: fx, fy, cx, cy halve.
base: thesis_sunny.yaml
name: thesis_sunny_960
image_scale: 0.5           # 960x540
