# Four drones flying east side by side, 150 m apart, through the zones of zones.ed269.json
# (utm4d detect / resolve --zones; README "UAS geographical zones"). Local ENU metres from the
# shared origin; each plan starts at 10:00:00Z on Tuesday 15 December 2026.
params: {delta: 50, tau: 5}
plans:
  - id: south           # crosses the authorisation zone (a notice) and the weekday zone at x = 400
    priority: 0
    max_speed: 20
    origin: {lat: 37.41, lon: -6.0, alt: 0.0}
    start: 2026-12-15T10:00:00Z
    waypoints: [[-600, -150, 30, 0], [600, -150, 30, 120]]
  - id: centre          # crosses the prohibited polygon
    priority: 1
    max_speed: 20
    origin: {lat: 37.41, lon: -6.0, alt: 0.0}
    start: 2026-12-15T10:00:00Z
    waypoints: [[-600, 0, 30, 0], [600, 0, 30, 120]]
  - id: north           # crosses the prohibited circle
    priority: 0
    max_speed: 20
    origin: {lat: 37.41, lon: -6.0, alt: 0.0}
    start: 2026-12-15T10:00:00Z
    waypoints: [[-600, 150, 30, 0], [600, 150, 30, 120]]
  - id: far_north       # crosses the expired temporary zone and the weekend zone: no infringement
    priority: 2
    max_speed: 20
    origin: {lat: 37.41, lon: -6.0, alt: 0.0}
    start: 2026-12-15T10:00:00Z
    waypoints: [[-600, 300, 30, 0], [600, 300, 30, 120]]
