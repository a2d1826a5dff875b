# A yard as real ones are packed: 21 containers in two tight rows along the route,
# mixed 20 ft, 40 ft and 40 ft high cube. Row A stands side by side (long sides 0.25 m
# apart, door ends towards the route); row B end to end (0.3 m apart, long sides towards
# the route). Counting must be exact: no two neighbours merged, no duplicates.
name: yard_rows
seed: 41
weather: sunny
ground: concrete
sun: {azimuth_deg: 160, elevation_deg: 42}
image_scale: 1.0
capture: {fps: 1.7, drop_prob: 0.1}
robot: {speed: 0.8, yaw_rate_deg: 30}
route: [[-2, 0], [44, 0]]
containers:
  - {id: A01, size: 20ft, color: blue, center: [1.220, 7.029], yaw_deg: 90, code: MSKU1000000}
  - {id: A02, size: 40ft, color: red, center: [3.908, 10.096], yaw_deg: 90, code: TCLU1079190, tag: {id: 20, face: door, height: 1.5, offset: 0.6}}
  - {id: A03, size: 20ft, color: grey, center: [6.596, 7.029], yaw_deg: 90, code: CMAU1158382}
  - {id: A04, size: 40ft_hc, color: green, center: [9.284, 10.096], yaw_deg: 90, code: HLXU1237576}
  - {id: A05, size: 20ft, color: orange, center: [11.972, 7.029], yaw_deg: 90, code: TGHU1316768}
  - {id: A06, size: 40ft, color: maroon, center: [14.660, 10.096], yaw_deg: 90, code: MAEU1395957, tag: {id: 21, face: door, height: 1.5, offset: 0.6}}
  - {id: A07, size: 20ft, color: teal, center: [17.348, 7.029], yaw_deg: 90, code: CSQU1475146}
  - {id: A08, size: 40ft_hc, color: white, center: [20.036, 10.096], yaw_deg: 90, code: OOLU1554339}
  - {id: A09, size: 20ft, color: yellow, center: [22.724, 7.029], yaw_deg: 90, code: SEGU1633527}
  - {id: A10, size: 40ft, color: brown, center: [25.412, 10.096], yaw_deg: 90, code: TRHU1712713, tag: {id: 22, face: door, height: 1.5, offset: 0.6}}
  - {id: A11, size: 20ft, color: darkblue, center: [28.100, 7.029], yaw_deg: 90, code: GESU1791908}
  - {id: A12, size: 40ft_hc, color: blue, center: [30.788, 10.096], yaw_deg: 90, code: BMOU1871092}
  - {id: A13, size: 20ft, color: red, center: [33.476, 7.029], yaw_deg: 90, code: MSKU1950282}
  - {id: A14, size: 40ft, color: grey, center: [36.164, 10.096], yaw_deg: 90, code: TCLU2029470, tag: {id: 23, face: door, height: 1.5, offset: 0.6}}
  - {id: A15, size: 20ft, color: green, center: [38.852, 7.029], yaw_deg: 90, code: CMAU2108663}
  - {id: A16, size: 40ft_hc, color: orange, center: [41.540, 10.096], yaw_deg: 90, code: HLXU2187850}
  - {id: B01, size: 20ft, color: orange, center: [3.029, -5.719], yaw_deg: 0, code: TGHU2267040, tag: {id: 24, face: left, height: 1.45}}
  - {id: B02, size: 40ft, color: white, center: [12.454, -5.719], yaw_deg: 0, code: MAEU2346237}
  - {id: B03, size: 20ft, color: darkblue, center: [21.879, -5.719], yaw_deg: 0, code: CSQU2425427, tag: {id: 25, face: left, height: 1.45}}
  - {id: B04, size: 20ft, color: grey, center: [28.237, -5.719], yaw_deg: 0, code: OOLU2504610}
  - {id: B05, size: 40ft, color: maroon, center: [37.662, -5.719], yaw_deg: 0, code: SEGU2583800, tag: {id: 26, face: left, height: 1.45}}
occluders:
  - {type: car, center: [15.0, -2.6], yaw_deg: 0, color: darkblue}
  - {type: pallet, center: [30.0, 2.8], yaw_deg: 15}
