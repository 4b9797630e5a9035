# Four ArduPilot Copter vehicles flown in GUIDED mode (velocity setpoints must be
# resent within GUID_TIMEOUT = 3 s; the 20 Hz loop does that).
#   swarmctl fly missions/ardupilot.yaml --sitl
name: ardupilot
description: four ArduPilot-flavoured quadcopters, GUIDED mode, two waypoints
origin: {lat_deg: -35.363261, lon_deg: 149.165230, alt_m: 584.0}   # ArduPilot SITL's CMAC
altitude_m: 12.0
autopilot: ardupilot

vehicles:
  - count: 4
    id: "copter-{n}"
    url: "udpin://127.0.0.1:{port}"
    port: 14540
    system_id: 1

waypoints:
  - {name: east, north_m: 0.0, east_m: 40.0, arrival_radius_m: 6.0}
  - {name: north-east, north_m: 35.0, east_m: 45.0, arrival_radius_m: 6.0}

obstacles:
  - {type: circle, center: [2.0, 22.0], radius: 2.5}

flocking:
  scheme: adaptive
  max_speed_m_s: 3.0

phases:
  mode: {timeout_s: 5, retries: 3}
  takeoff: {timeout_s: 40, retries: 2}

geofence:
  polygon: [[-30, -30], [60, -30], [60, 70], [-30, 70]]
  ceiling_m: 40.0
  action: rtl

end: land

sitl:
  speedup: 2.0
  layout: {type: grid, spacing_m: 4.0}
