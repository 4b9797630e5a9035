# Five PX4 vehicles behind ONE link: a telemetry radio or a MAVLink router that
# multiplexes many system ids onto one UDP port.  Vehicles with the same url
# share that link; the link layer opens it once and routes by system id.
#   swarmctl fly missions/shared-port.yaml --sitl
name: shared-port
description: five vehicles, one UDP port, system ids 1-5
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
altitude_m: 10.0

vehicles:
  - count: 5
    id: "px4-{n}"
    url: "udpin://127.0.0.1:14550"
    system_id: 1

waypoints:
  - {name: goal, north_m: 45.0, east_m: 15.0, arrival_radius_m: 6.0}

obstacles:
  - {type: circle, center: [22.0, 6.0], radius: 2.5}

end: land

sitl:
  speedup: 2.0
  layout: {type: line, spacing_m: 4.0}
