# A few frames of small images: for fast tests.
name: tiny
seed: 3
weather: sunny
sun: {azimuth_deg: 200, elevation_deg: 40}
image_scale: 0.25          # 480x270
capture: {fps: 1.7, drop_prob: 0.0}
robot: {speed: 0.8, yaw_rate_deg: 30}
route: [[0, 0], [2.4, 0]]
containers:
  - {id: B1, size: 20ft, color: blue, center: [2.0, 4.5], yaw_deg: 0, code: MSKU1234565,
     tag: {id: 1, face: right, height: 1.4}}
  - {id: R1, size: 40ft, color: red, center: [4.0, -5.0], yaw_deg: 0, code: TGHU7654320,
     tag: {id: 2, face: left, height: 1.4}}
occluders:
  - {type: pallet, center: [6.0, -2.8]}
