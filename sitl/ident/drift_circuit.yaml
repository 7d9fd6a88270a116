# Identification flight for the EKF velocity-estimate drift (not a shipped plan, not in the
# model table): three laps of a 50 m square, one each at 2.0, 3.0 and 3.5 m/s, climbing
# 10 -> 15 m on the second and back down on the third; ~230 s. Local ENU metres; t in seconds.
id: drift_circuit
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0, y: 0.0, z: 10.00, t: 0.00}
  - {x: 50.0, y: 0.0, z: 10.00, t: 25.00}
  - {x: 50.0, y: 50.0, z: 10.00, t: 50.00}
  - {x: 0.0, y: 50.0, z: 10.00, t: 75.00}
  - {x: 0.0, y: 0.0, z: 10.00, t: 100.00}
  - {x: 50.0, y: 0.0, z: 11.25, t: 116.67}
  - {x: 50.0, y: 50.0, z: 12.50, t: 133.34}
  - {x: 0.0, y: 50.0, z: 13.75, t: 150.01}
  - {x: 0.0, y: 0.0, z: 15.00, t: 166.68}
  - {x: 50.0, y: 0.0, z: 13.75, t: 180.97}
  - {x: 50.0, y: 50.0, z: 12.50, t: 195.26}
  - {x: 0.0, y: 50.0, z: 11.25, t: 209.55}
  - {x: 0.0, y: 0.0, z: 10.00, t: 223.84}
