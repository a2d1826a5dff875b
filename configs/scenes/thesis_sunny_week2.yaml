# The thesis yard a week later, for `vat diff`: B1 moved 3 m, G1 gone, a new container N1,
# and a new mission: another route, and the robot's vision frame starts elsewhere.
base: thesis_sunny.yaml
seed: 12
move:
  B1: {center: [5.0, 8.8]}
remove: [G1]
add:
  - {id: N1, size: 20ft, color: green, center: [26.5, 8.5], yaw_deg: 0, code: OOLU1144550}
route: [[-1.0, 0.6], [29.5, 0.6], [29.5, -7.2]]
vision_frame: {x: -1.0, y: 0.6, yaw_deg: 12.0}
