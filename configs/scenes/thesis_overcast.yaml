# After the thesis survey (overcast): the same yard on a grey day, a new mission (slightly
# different route), tags with the thesis' overcast IDs 1, 3, 4, 18 on B1, R1, B2, Y1.
name: thesis_overcast
seed: 23
weather: overcast
sun: {azimuth_deg: 150, elevation_deg: 30}
image_scale: 1.0
capture: {fps: 1.7, drop_prob: 0.12}
robot: {speed: 1.0, yaw_rate_deg: 30}
route: [[0, 0.3], [30.3, 0.3], [30.3, -7.3]]
containers:
  - {id: B1, size: 20ft, color: blue, center: [5.0, 5.8], yaw_deg: 0, code: MSKU9070323,
     tag: {id: 1, face: right, height: 1.35}}
  - {id: R1, size: 40ft, color: red, center: [8.0, -7.2], yaw_deg: 0, code: TCLU1239873,
     tag: {id: 3, face: left, height: 1.55, offset: 2.0}}
  - {id: G1, size: 20ft, color: grey, center: [14.5, 6.6], yaw_deg: 90, code: CMAU4561200}
  - {id: B2, size: 40ft, color: blue, center: [21.0, -6.9], yaw_deg: 0, code: HLXU8734569,
     tag: {id: 4, face: left, height: 1.45, offset: -2.5}}
  - {id: Y1, size: 20ft, color: yellow, center: [30.0, -14.6], yaw_deg: 0, code: TGHU3015526,
     tag: {id: 18, face: left, height: 1.4}}
occluders:
  - {type: car, center: [7.5, -4.3], yaw_deg: 4, color: silver}
  - {type: pallet, center: [2.5, 3.6], yaw_deg: 10}
  - {type: pallet, center: [3.9, 3.7], yaw_deg: -5}
  - {type: scaffolding, center: [20.5, 5.2], yaw_deg: 0}
  - {type: box, center: [27.0, 4.5], size: [3.0, 2.2, 2.4], color: white}
