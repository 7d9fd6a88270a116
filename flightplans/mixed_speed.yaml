# Segments with different scheduled speeds: 30 m east slowly (1.5 m/s, 20 s), 35 m east fast
# (3.5 m/s, 10 s), then 30 m north at 2.0 m/s (15 s); 95 m in 45 s, max speed 4 m/s. A follower
# with one fixed cruise speed (``constant``, the mean 2.11 m/s) is early on the slow segment and
# late on the fast one; a 4D follower keeps every waypoint time. Local ENU metres; t in seconds.
id: mixed_speed
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0,  y: 0.0,  z: 10.0, t: 0.0}
  - {x: 30.0, y: 0.0,  z: 10.0, t: 20.0}
  - {x: 65.0, y: 0.0,  z: 10.0, t: 30.0}
  - {x: 65.0, y: 30.0, z: 10.0, t: 45.0}
