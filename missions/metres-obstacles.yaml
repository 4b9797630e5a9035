# One step past the paper: the obstacle scenario in metres, flown with first-order
# multicopter dynamics (velocity lag and an acceleration limit) at a 10 Hz control rate.
# 1 paper unit = 0.25 m: a 300 m x 175 m field, perception 12.5 m, separation and
# avoidance ranges 10 m, crash closer than 2 m, at most 3 m/s. The law is the paper's
# (preset paper: T_s and T_a applied, conventional {5.2:5.2:2:1:1}, no minimum speed).
#   swarmctl experiment missions/metres-obstacles.yaml --scheme both --episodes 200
#   ... --set dynamics.backend=ideal      (the same in metres without the lag)
#   ... --set swarm.drones=50             (50 drones)
name: metres-obstacles
description: paper obstacle scenario in metres with multicopter dynamics, 10 Hz law
units: m
world:
  size: [300, 175]
  edges: walls                # a real field has edges, not a torus
  target: [287.5, 162.5]
  arrival_radius: 12.5
  obstacles:
    generator: paper
    scale: 0.25               # metres per paper unit
    collide_with: shapes      # crash = within collision_distance of the diamond itself
swarm:
  drones: 10
  start_region: [7.5, 7.5, 50, 29.2]
flocking:
  preset: paper
  perception_radius: 12.5
  separation_range: 10.0
  avoidance_range: 10.0
  d_min: 4.0
  max_speed: 3.0              # m/s
dynamics:
  backend: multicopter
  dt: 0.1                     # s per update (10 Hz)
  time_constant_s: 0.5
  max_accel_m_s2: 3.0
procedure:
  updates_per_frame: 1
  update: simultaneous
  collision_distance: 2.0
  drone_collisions_from_frame: 50   # 5 s to spread out from the random start
  frame_cap: 3000                   # 300 s
  capped_episodes: include
episodes: 200
seed: 0
