"""The adaptive-weight Reynolds flocking law, as a pure numpy library.

    from swarmctl.flocking import FlockParams, compute
    out = compute(positions, velocities, obstacles, target, FlockParams.paper())

See docs/algorithm.md for the law, the equation-to-code map and the choices made
where the paper is ambiguous.
"""

from swarmctl.flocking.law import FlockOutput, Scheme, compute
from swarmctl.flocking.neighbours import DENSE_MAX_N, SearchMethod
from swarmctl.flocking.params import RULES, FixedWeights, FlockParams, Repulsion

__all__ = [
    "DENSE_MAX_N",
    "RULES",
    "FixedWeights",
    "FlockOutput",
    "FlockParams",
    "Repulsion",
    "Scheme",
    "SearchMethod",
    "compute",
]
