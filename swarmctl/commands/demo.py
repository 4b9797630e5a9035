"""``swarmctl demo``: fly the flocking law on a small simulated swarm in the terminal.

No network, no simulator process: ideal kinematics in paper units, printing the
flock's compactness and distance to target as it goes. A quick look at the law;
``swarmctl fly missions/demo.yaml --sitl`` is the real thing.
"""

from __future__ import annotations

import argparse

import numpy as np

from swarmctl.errors import UserError
from swarmctl.flocking import FlockParams, compute


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--drones", type=int, default=10, help="number of drones (default 10)")
    parser.add_argument("--steps", type=int, default=1500, help="maximum updates (default 1500)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the start positions")
    parser.add_argument("--scheme", choices=["adaptive", "conventional"], default="adaptive")


def run(args: argparse.Namespace) -> int:
    if args.drones < 1:
        raise UserError(f"--drones: must be at least 1, got {args.drones}")
    if args.steps < 1:
        raise UserError(f"--steps: must be at least 1, got {args.steps}")
    params = FlockParams.paper()
    rng = np.random.default_rng(args.seed)
    pos = np.column_stack([rng.uniform(30, 200, args.drones), rng.uniform(30, 116.7, args.drones)])
    vel = np.zeros_like(pos)
    target = np.array([1150.0, 650.0])
    print(f"{args.drones} drones, {args.scheme} scheme, target {target.tolist()} (paper units)")
    print(f"{'step':>5} {'compactness':>12} {'to target':>10} {'min sep':>8}")
    for step in range(args.steps + 1):
        diff = pos[:, None] - pos[None]
        dist = np.sqrt((diff**2).sum(-1))
        iu = np.triu_indices(len(pos), 1)
        compact = float(dist[iu].mean()) if len(pos) > 1 else 0.0
        min_sep = float(dist[iu].min()) if len(pos) > 1 else float("nan")
        centre_to_target = float(np.linalg.norm(pos.mean(0) - target))
        if step % 100 == 0 or centre_to_target < 50:
            print(f"{step:>5} {compact:>12.1f} {centre_to_target:>10.1f} {min_sep:>8.1f}")
        if centre_to_target < 50:
            print(f"arrived after {step} updates")
            return 0
        vel = compute(pos, vel, None, target, params, scheme=args.scheme).velocity
        pos = pos + vel
    print("did not arrive within the step limit")
    return 1
