# The fault matrix's fast-time scenario (bench/fault_matrix_fast.py): metres-obstacles.yaml
# (10 drones, the paper's obstacles in metres, multicopter at 10 Hz, crash closer than 2 m,
# 300 s cap) changed where the SITL cells of the same matrix differ from it:
# - starts at rest at least 4 m apart (the SITL takes off from a 4 m grid), so drone-drone
#   crashes count from the first frame (no grace period for random starts);
# - the multicopter's velocity loop rejects a steady wind with a 1 s time constant, as the
#   SITL's (sitl_sim SimConfig.wind_rejection_s);
# - the guard (switched on per cell by the bench) is in charge of every drone from the
#   first update, and plans for GNSS errors up to 5 sigma (tail exp(-12.5) = 4e-6).
#   .venv/bin/python -m bench.fault_matrix --fast-only --episodes 100 --doc docs/reliability.md
name: fault-matrix
description: metres-obstacles with spaced starts, wind rejection and the guard from the start
units: m
world:
  size: [300, 175]
  edges: walls
  target: [287.5, 162.5]
  arrival_radius: 12.5
  obstacles:
    generator: paper
    scale: 0.25
    collide_with: shapes
swarm:
  drones: 10
  start_region: [7.5, 7.5, 50, 29.2]
  start_min_spacing_m: 4.0
flocking:
  preset: paper
  perception_radius: 12.5
  separation_range: 10.0
  avoidance_range: 10.0
  d_min: 4.0
  max_speed: 3.0
dynamics:
  backend: multicopter
  dt: 0.1
  time_constant_s: 0.5
  max_accel_m_s2: 3.0
  wind_rejection_s: 1.0
procedure:
  updates_per_frame: 1
  update: simultaneous
  collision_distance: 2.0
  drone_collisions_from_frame: 0
  frame_cap: 3000
  capped_episodes: include
guard:
  engage: at_start
  noise_sigmas: 5.0
episodes: 200
seed: 0
