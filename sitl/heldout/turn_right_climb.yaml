# Held out from the follower's tuning (issue 12: tuned on flightplans/single.yaml and
# turn_climb.yaml, reported on this one too): 40 m east at 8 m, a sharp right turn to the south
# climbing 7 m over the next 30.8 m, then 20 m east level at 15 m; a constant 3.0 m/s schedule
# (times = arc length / 3.0), max speed 4 m/s. Local ENU metres; t in seconds.
id: turn_right_climb
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0,  y: 0.0,   z: 8.0,  t: 0.0}
  - {x: 40.0, y: 0.0,   z: 8.0,  t: 13.333}
  - {x: 40.0, y: -30.0, z: 15.0, t: 23.602}
  - {x: 60.0, y: -30.0, z: 15.0, t: 30.269}
