# The README's main job: six PX4 quadcopters flock past three obstacles to two
# waypoints, then land.  Fly it against the bundled simulator:
#   swarmctl fly missions/demo.yaml --sitl
name: demo
description: six PX4 vehicles, two waypoints, three obstacles
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}   # PX4 SITL's default home
altitude_m: 10.0
autopilot: px4

vehicles:
  - count: 6
    id: "px4-{n}"
    url: "udpin://127.0.0.1:{port}"   # the SITL sends vehicle i to 14540 + i
    port: 14540
    system_id: 1

waypoints:
  - {name: gap, north_m: 30.0, east_m: 5.0, arrival_radius_m: 5.0}
  - {name: goal, north_m: 55.0, east_m: 12.0, arrival_radius_m: 5.0}

obstacles:
  - {type: circle, center: [15.0, -4.0], radius: 2.0}
  - {type: box, center: [20.0, 10.0], size: [3.0, 3.0], yaw_deg: 30}
  - {type: diamond, center: [42.0, 2.0], half_diagonal: 2.5}

flocking:
  scheme: adaptive
  perception_radius_m: 12.0
  separation_range_m: 8.0
  avoidance_range_m: 8.0
  max_speed_m_s: 5.0

failsafe:
  stale_after_s: 1.0
  lost_after_s: 5.0
  min_separation_m: 1.0

geofence:
  polygon: [[-20, -30], [70, -30], [70, 45], [-20, 45]]
  ceiling_m: 30.0
  action: hold

end: land

log:
  directory: logs/demo

sitl:
  speedup: 1.0
  layout: {type: grid, spacing_m: 4.0, center_ne_m: [0.0, 0.0]}
