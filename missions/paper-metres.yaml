# The paper's obstacle scenario (reproduction.md) in metres, 10 PX4 quadcopters.
# Scale: 1 paper unit = 0.2 m, with paper x -> north and paper y -> east:
#   world 1200 x 700 units -> 240 m x 140 m; target (1150, 650) -> (230 N, 130 E);
#   arrival within 50 units -> 10 m; 8 diamonds of half-diagonal 25 units -> 5 m,
#   left vertices drawn once (seed 5) from the paper's middle region; the two
#   point-walls near the target corner become two thin boxes.
# Flocking ranges keep the paper's ratios (c = 0.8 r_p, d_min = 0.4 c) at
# quadcopter scale; speed is a real vehicle's 3 m/s, not 1.2 units/step.
#   swarmctl fly missions/paper-metres.yaml --sitl
name: paper-metres
description: the paper's obstacle scenario in metres with 10 PX4-flavoured vehicles
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
altitude_m: 10.0
autopilot: px4

vehicles:
  - count: 10
    id: "px4-{n}"
    url: "udpin://127.0.0.1:{port}"
    port: 14540
    system_id: 1

waypoints:
  - {name: target, north_m: 230.0, east_m: 130.0, arrival_radius_m: 10.0}

obstacles:
  - {type: diamond, left: [140.6, 80.4], half_diagonal: 5.0}
  - {type: diamond, left: [43.4, 80.4], half_diagonal: 5.0}
  - {type: diamond, left: [110.4, 65.8], half_diagonal: 5.0}
  - {type: diamond, left: [134.6, 54.2], half_diagonal: 5.0}
  - {type: diamond, left: [187.0, 42.6], half_diagonal: 5.0}
  - {type: diamond, left: [81.6, 59.2], half_diagonal: 5.0}
  - {type: diamond, left: [125.6, 60.4], half_diagonal: 5.0}
  - {type: diamond, left: [59.6, 42.2], half_diagonal: 5.0}
  - {type: box, center: [240.0, 122.5], size: [0.4, 35.0]}   # wall x = 1200, y in [525, 700)
  - {type: box, center: [210.0, 140.0], size: [60.0, 0.4]}   # wall y = 700, x in [900, 1200)

flocking:
  scheme: adaptive
  perception_radius_m: 10.0
  separation_range_m: 8.0
  avoidance_range_m: 8.0
  d_min_m: 3.2
  ideal_neighbours: 6
  max_speed_m_s: 3.0
  obstacle_spacing_m: 0.6     # the paper sampled diamonds every 3 units

failsafe:
  min_separation_m: 1.6       # the paper's 8-unit drone diameter

geofence:
  polygon: [[0, 0], [241, 0], [241, 141], [0, 141]]
  ceiling_m: 25.0

phases:
  flock: {timeout_s: 300}

end: land

log:
  directory: logs/paper-metres

sitl:
  speedup: 5.0
  # the paper's start region x in [30, 200], y in [30, 116.7] units -> 6-40 m N, 6-23 m E
  layout: {type: grid, spacing_m: 4.0, center_ne_m: [23.0, 15.0]}
