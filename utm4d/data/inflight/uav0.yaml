# The paper's in-flight tests (section 4.2, Fig. 14-16): three drones in one local ENU frame
# (shared origin, x east / y north / z up, metres; t seconds), all at 10 m, 2.667 m/s cruise, max 4 m/s.
#   uav0 (priority 0): 100 m east along y = 0, (0,0) -> (100,0), t 0 -> 37.5 s.
#   uav1 (priority 1): 100 m north along x = 40, (40,-41) -> (40,59), t 0 -> 37.5 s.
#   uav2 (priority 0): 120 m south along x = 80, (80,100) -> (80,-20), t 0 -> 45 s: lasts 7.5 s more
#                      (same cruise speed, so 20 m longer).
# Checked with utm4d.monitoring.detect_exhaustive on Traffic.from_plans(plans, tau=5), delta = 10 m
# (tests/test_tracking.py::test_shipped_uav_geometry):
#   * uav0-uav1 conflict at t = 15 s only: uav0 at (40,0), uav1 at (40,-1), 1 m apart. uav1 has the
#     higher priority, so uav0 is pushed aside: `utm4d resolve uav0.yaml uav1.yaml uav2.yaml
#     --delta 10 --tau 5 -o OUT` moves its t = 15 s waypoint (of the 5 s resampled plan) to (40,9):
#     105.5 m instead of 100 m, still due at 37.5 s (3.22 m/s on the detour); no conflict left.
#   * the resolved uav0 passes (80,0) at 30 s; uav2 crosses the same point at 37.5 s: no conflict
#     on schedule (closest 14.1 m at t = 33.75 s); uav1-uav2 never closer than 40 m.
#   * a uav0 flying the resolved plan at a constant 2.667 m/s (no 4D follower, Fig. 16) is ~7.5 s
#     late there (utm4d.tracking.simulate, PX4 model, seed 0: passes (80,0) at 37.6 s) and meets
#     uav2 (0.02 m); the resolved plan shifted 2 s late: 10.4 m, 4 s: 6.6 m. The 4D followers pass
#     at 30.0 s and stay 14 m from uav2.
id: uav0
priority: 0
max_speed: 4.0
origin: {lat: 37.4100, lon: -6.0000, alt: 0.0}
waypoints:
  - {x: 0.0,   y: 0.0, z: 10.0, t: 0.0}
  - {x: 20.0,  y: 0.0, z: 10.0, t: 7.5}
  - {x: 40.0,  y: 0.0, z: 10.0, t: 15.0}
  - {x: 60.0,  y: 0.0, z: 10.0, t: 22.5}
  - {x: 80.0,  y: 0.0, z: 10.0, t: 30.0}
  - {x: 100.0, y: 0.0, z: 10.0, t: 37.5}
