# Five drones over a 1 km square: four cross its centre at t = 50 s, the fifth (highest priority)
# cuts across their paths off-centre. The README's first `utm4d resolve` run; it clears with the
# default joint direction, in continuous mode and with the time-shift baseline.
# The paper's scalability parameters (section 4.1): safety distance 50 m, inter-waypoint period
# 5 s, 100 x 100 x 100 m cells, cruise 10-14 m/s, max speed 20 m/s.
# Plans give only their end points; `utm4d` resamples them to tau (uav4 keeps its own phase,
# starting at t = 2.5 s). Local ENU metres (x east, y north, z up), t seconds; larger priority wins.
params: {delta: 50.0, tau: 5.0, cell: 100.0}
plans:
  - id: uav0          # west -> east
    priority: 0
    max_speed: 20.0
    waypoints:
      - [0.0, 500.0, 50.0, 0.0]
      - [1000.0, 500.0, 50.0, 100.0]
  - id: uav1          # south -> north, highest but one priority
    priority: 1
    max_speed: 20.0
    waypoints:
      - [500.0, 0.0, 50.0, 0.0]
      - [500.0, 1000.0, 50.0, 100.0]
  - id: uav2          # south-west -> north-east, climbing
    priority: 0
    max_speed: 20.0
    waypoints:
      - [0.0, 0.0, 40.0, 0.0]
      - [1000.0, 1000.0, 70.0, 100.0]
  - id: uav3          # east -> west, almost head-on with uav0
    priority: 0
    max_speed: 20.0
    waypoints:
      - [1000.0, 480.0, 45.0, 0.0]
      - [0.0, 520.0, 45.0, 100.0]
  - id: uav4          # north-west -> south-east, off-centre, highest priority, own phase
    priority: 2
    max_speed: 20.0
    waypoints:
      - [100.0, 1000.0, 55.0, 2.5]
      - [1000.0, 100.0, 55.0, 92.5]
