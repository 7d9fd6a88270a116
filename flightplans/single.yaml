# The paper's single-drone case (section 4.2, Fig. 13): a straight 100 m plan, last waypoint at
# 37.5 s, 2.7 m/s cruise (100 m / 37.5 s), max speed 4 m/s; the drone starts from rest, so the
# follower first runs at its speed cap to catch up (Fig. 13b). Local ENU metres; t in seconds.
id: single
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0,   y: 0.0, z: 10.0, t: 0.0}
  - {x: 25.0,  y: 0.0, z: 10.0, t: 9.375}
  - {x: 50.0,  y: 0.0, z: 10.0, t: 18.75}
  - {x: 75.0,  y: 0.0, z: 10.0, t: 28.125}
  - {x: 100.0, y: 0.0, z: 10.0, t: 37.5}
