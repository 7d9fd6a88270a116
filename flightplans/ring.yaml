# The ring (issue 25): 8 drones evenly spaced on a 60 m circle, each flying straight through the
# centre to the opposite point at 4 m/s (max 5 m/s) and 10 m, all at the centre at t = 15 s: every
# pair is in conflict at one point and instant. ringK has priority K (ring7 goes straight).
# Made by utm4d.scenarios.ring_plans() (tests/test_ring.py keeps this file identical to it);
# flown through the hub by `utm4d demo --scenario 4` (mock, or --px4 DIR for real PX4 SITL).
params: {delta: 10.0, tau: 5.0}
plans:
- id: ring0
  priority: 0
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: 60.0, y: 0.0, z: 10.0, t: 0.0}
  - {x: 40.0, y: 0.0, z: 10.0, t: 5.0}
  - {x: 20.0, y: 0.0, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: -20.0, y: 0.0, z: 10.0, t: 20.0}
  - {x: -40.0, y: 0.0, z: 10.0, t: 25.0}
  - {x: -60.0, y: 0.0, z: 10.0, t: 30.0}
- id: ring1
  priority: 1
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: 42.426407, y: 42.426407, z: 10.0, t: 0.0}
  - {x: 28.284271, y: 28.284271, z: 10.0, t: 5.0}
  - {x: 14.142136, y: 14.142136, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: -14.142136, y: -14.142136, z: 10.0, t: 20.0}
  - {x: -28.284271, y: -28.284271, z: 10.0, t: 25.0}
  - {x: -42.426407, y: -42.426407, z: 10.0, t: 30.0}
- id: ring2
  priority: 2
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: 0.0, y: 60.0, z: 10.0, t: 0.0}
  - {x: 0.0, y: 40.0, z: 10.0, t: 5.0}
  - {x: 0.0, y: 20.0, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: 0.0, y: -20.0, z: 10.0, t: 20.0}
  - {x: 0.0, y: -40.0, z: 10.0, t: 25.0}
  - {x: 0.0, y: -60.0, z: 10.0, t: 30.0}
- id: ring3
  priority: 3
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: -42.426407, y: 42.426407, z: 10.0, t: 0.0}
  - {x: -28.284271, y: 28.284271, z: 10.0, t: 5.0}
  - {x: -14.142136, y: 14.142136, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: 14.142136, y: -14.142136, z: 10.0, t: 20.0}
  - {x: 28.284271, y: -28.284271, z: 10.0, t: 25.0}
  - {x: 42.426407, y: -42.426407, z: 10.0, t: 30.0}
- id: ring4
  priority: 4
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: -60.0, y: 0.0, z: 10.0, t: 0.0}
  - {x: -40.0, y: 0.0, z: 10.0, t: 5.0}
  - {x: -20.0, y: 0.0, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: 20.0, y: 0.0, z: 10.0, t: 20.0}
  - {x: 40.0, y: 0.0, z: 10.0, t: 25.0}
  - {x: 60.0, y: 0.0, z: 10.0, t: 30.0}
- id: ring5
  priority: 5
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: -42.426407, y: -42.426407, z: 10.0, t: 0.0}
  - {x: -28.284271, y: -28.284271, z: 10.0, t: 5.0}
  - {x: -14.142136, y: -14.142136, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: 14.142136, y: 14.142136, z: 10.0, t: 20.0}
  - {x: 28.284271, y: 28.284271, z: 10.0, t: 25.0}
  - {x: 42.426407, y: 42.426407, z: 10.0, t: 30.0}
- id: ring6
  priority: 6
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: 0.0, y: -60.0, z: 10.0, t: 0.0}
  - {x: 0.0, y: -40.0, z: 10.0, t: 5.0}
  - {x: 0.0, y: -20.0, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: 0.0, y: 20.0, z: 10.0, t: 20.0}
  - {x: 0.0, y: 40.0, z: 10.0, t: 25.0}
  - {x: 0.0, y: 60.0, z: 10.0, t: 30.0}
- id: ring7
  priority: 7
  max_speed: 5.0
  origin: {lat: 37.41, lon: -6.0, alt: 0.0}
  waypoints:
  - {x: 42.426407, y: -42.426407, z: 10.0, t: 0.0}
  - {x: 28.284271, y: -28.284271, z: 10.0, t: 5.0}
  - {x: 14.142136, y: -14.142136, z: 10.0, t: 10.0}
  - {x: 0.0, y: 0.0, z: 10.0, t: 15.0}
  - {x: -14.142136, y: 14.142136, z: 10.0, t: 20.0}
  - {x: -28.284271, y: 28.284271, z: 10.0, t: 25.0}
  - {x: -42.426407, y: 42.426407, z: 10.0, t: 30.0}
