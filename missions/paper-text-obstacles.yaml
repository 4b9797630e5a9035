# "Flights with obstacles" run as the paper's text states it, not as the authors' program
# did (compare missions/paper-obstacles.yaml; docs/results.md explains the differences):
# T_s and T_a on both repulsive rules, no minimum speed, the conventional baseline
# {5.2:5.2:2:1:1} with unit repulsions, an 8-unit collision distance, one update per
# frame, and no episode dropped (a generous cap, capped episodes included). One thing is
# kept from the authors' program: drone-drone checks start at frame 50, otherwise drones
# whose random starts are closer than 8 count as crashes at frame 1 (about 1 per episode).
#   swarmctl experiment missions/paper-text-obstacles.yaml --scheme both --episodes 200
name: paper-text-obstacles
description: the paper's law and metric as written, 10 drones, 8 random diamonds
units: unit
world:
  size: [1200, 700]
  edges: wrap
  target: [1150, 650]
  arrival_radius: 50
  obstacles:
    generator: paper
    collide_with: points
swarm:
  drones: 10
  start_region: [30, 30, 200, 116.7]
flocking:
  preset: paper               # Table 1; conventional {5.2:5.2:2:1:1}, unit repulsion
dynamics:
  backend: ideal
  dt: 1.0
procedure:
  updates_per_frame: 1
  update: simultaneous
  order: command_first
  collision_distance: 8       # "collision distance 8 (drone diameter)"
  drone_collisions_from_frame: 50
  frame_cap: 3000
  capped_episodes: include
episodes: 200
seed: 0
