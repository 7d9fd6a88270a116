# A 90-degree turn and a climb: 50 m east at 10 m, then a sharp left turn to the north climbing
# 10 m over the next 31.6 m (0.85 m/s up), then 20 m north level at 20 m. 101.6 m in 37.638 s:
# a constant 2.7 m/s schedule (times = arc length / 2.7 m/s), max speed 4 m/s. Local ENU metres
# (x east, y north, z up); t in seconds. Exercises corner tracking and the vertical response lag.
id: turn_climb
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0,  y: 0.0,  z: 10.0, t: 0.0}
  - {x: 50.0, y: 0.0,  z: 10.0, t: 18.519}
  - {x: 50.0, y: 30.0, z: 20.0, t: 30.231}
  - {x: 50.0, y: 50.0, z: 20.0, t: 37.638}
