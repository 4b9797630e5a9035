# Five PX4 vehicles whose EKF origins differ (they were switched on at different
# places), so each one's LOCAL_POSITION_NED is in its own frame.  The controller
# flocks them in one shared frame built from GLOBAL_POSITION_INT about `origin`.
#   swarmctl fly missions/different-origins.yaml --sitl
name: different-origins
description: five vehicles with EKF origins up to 60 m apart
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
altitude_m: 10.0

vehicles:
  - count: 5
    id: "px4-{n}"
    url: "udpin://127.0.0.1:{port}"
    port: 14540
    system_id: 1

waypoints:
  - {name: goal, north_m: 50.0, east_m: -10.0, arrival_radius_m: 6.0}

end: land

sitl:
  speedup: 2.0
  layout: {type: grid, spacing_m: 4.0}
  vehicles:
    # where each vehicle's EKF origin lies in the mission frame (north, east, down m)
    px4-2: {origin_offset_ned_m: [35.0, -20.0, 0.0]}
    px4-3: {origin_offset_ned_m: [-60.0, 15.0, -3.0]}
    px4-4: {origin_offset_ned_m: [8.0, 44.0, 1.5]}
    px4-5: {origin_offset_ned_m: [-12.0, -52.0, 0.0]}
