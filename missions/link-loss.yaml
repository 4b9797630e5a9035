# Six PX4 vehicles; px4-3's link goes silent 12 s into the run (SITL fault).  The
# controller marks it stale after 1 s (commands hold, drops it from the others'
# neighbour sets, keeps its last position as an obstacle) and lost after 3 s; the
# other five finish the route.
#   swarmctl fly missions/link-loss.yaml --sitl
name: link-loss
description: one vehicle's link dies mid-flight; the rest finish
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
altitude_m: 10.0

vehicles:
  - count: 6
    id: "px4-{n}"
    url: "udpin://127.0.0.1:{port}"
    port: 14540
    system_id: 1

waypoints:
  - {name: goal, north_m: 70.0, east_m: 0.0, arrival_radius_m: 6.0}

failsafe:
  stale_after_s: 1.0
  stale_action: hold
  lost_after_s: 3.0
  abort_on_vehicle_failure: false

end: land

sitl:
  speedup: 2.0
  layout: {type: grid, spacing_m: 4.0}
  faults:
    - {vehicle: px4-3, type: link_silent, at_s: 12.0}
