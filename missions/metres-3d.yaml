# The metres obstacle scenario in 3-D (world.dimensions: 3): the same field, dynamics
# and law as metres-obstacles.yaml, with the drones starting in a 3-D box (altitudes
# 4-24 m) and migrating to a target at 10 m altitude. The paper's diamonds and walls
# become vertical columns from the ground to 16 m: below a column's top the distance
# to it is the horizontal one, above it the distance to its top face; drones may fly
# over them. Drone-drone crashes, min separation, near misses, compactness and paths
# are measured in 3-D; arrival is within 12.5 m (3-D) of the target.
#   swarmctl experiment missions/metres-3d.yaml --scheme both --episodes 40
#   ... --trace-episode 0 --json out/3d.json   (the trace holds (T, N, 3) positions)
#   ... --set world.obstacles.height=null      (columns up to the 40 m ceiling)
name: metres-3d
description: metres obstacle scenario in 3-D, columns 16 m tall, target at 10 m altitude
units: m
world:
  dimensions: 3
  size: [300, 175, 40]        # width, depth, ceiling (m): z is clamped to [0, 40]
  edges: walls
  target: [287.5, 162.5, 10.0]
  arrival_radius: 12.5
  obstacles:
    generator: paper
    scale: 0.25               # metres per paper unit
    collide_with: shapes      # crash = within collision_distance of the column itself
    height: 16.0              # columns from the ground to 16 m
    vertical_spacing: 1.25    # layers of avoidance points every 1.25 m up to the top
swarm:
  drones: 10
  start_region: [7.5, 7.5, 50, 29.2]
  start_altitude: [4.0, 24.0]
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
