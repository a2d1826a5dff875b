# After the thesis survey (sunny): five containers along a route with no loops, the robot
# mostly walking forward, one clockwise turn late in the route; B1, R1, B2, Y1 tagged
# (IDs 1, 2, 8, 10), G1 untagged; a car partly hides R1; Y1 lies ahead after the turn and
# is seen mostly by the forward camera c2.
name: thesis_sunny
seed: 11
weather: sunny
sun: {azimuth_deg: 215, elevation_deg: 36}
image_scale: 1.0
capture: {fps: 1.7, drop_prob: 0.08}
robot: {speed: 1.0, yaw_rate_deg: 30}
route: [[0, 0], [30, 0], [30, -7.5]]
containers:
  - {id: B1, size: 20ft, color: blue, center: [5.0, 5.8], yaw_deg: 0, code: MSKU9070323,
     tag: {id: 1, face: right, height: 1.35}}
  - {id: R1, size: 40ft, color: red, center: [8.0, -7.2], yaw_deg: 0, code: TCLU1239873,
     tag: {id: 2, face: left, height: 1.55, offset: 2.0}}
  - {id: G1, size: 20ft, color: grey, center: [14.5, 6.6], yaw_deg: 90, code: CMAU4561200}
  - {id: B2, size: 40ft, color: blue, center: [21.0, -6.9], yaw_deg: 0, code: HLXU8734569,
     tag: {id: 8, face: left, height: 1.45, offset: -2.5}}
  - {id: Y1, size: 20ft, color: yellow, center: [30.0, -14.6], yaw_deg: 0, code: TGHU3015526,
     tag: {id: 10, face: left, height: 1.4}}
occluders:
  - {type: car, center: [7.5, -4.3], yaw_deg: 4, color: silver}
  - {type: pallet, center: [2.5, 3.6], yaw_deg: 10}
  - {type: pallet, center: [3.9, 3.7], yaw_deg: -5}
  - {type: scaffolding, center: [20.5, 5.2], yaw_deg: 0}
  - {type: box, center: [27.0, 4.5], size: [3.0, 2.2, 2.4], color: white}
