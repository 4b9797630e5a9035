"""The simulated world and vehicle dynamics, shared by the experiments and the SITL.

    from swarmctl.sim import ObstacleField, make_dynamics

``swarmctl.sim.world`` owns obstacle fields, seeded layouts, collisions, arrival and
world edges; ``swarmctl.sim.dynamics`` owns the dynamics backends behind one
``step()`` contract. Both are pure numpy on top of ``swarmctl.obstacles`` and
``swarmctl.errors``: the fast-time experiments (``swarmctl.experiment``) and the
MAVLink SITL (``sitl_sim``) build on them, and nothing here imports either.
"""

from swarmctl.sim.dynamics import (
    BACKENDS,
    DynamicsBackend,
    IdealDynamics,
    KinematicState,
    MulticopterDynamics,
    make_dynamics,
)
from swarmctl.sim.world import (
    PAPER_ARRIVAL_RADIUS,
    PAPER_COLLISION_DISTANCE,
    PAPER_START_REGION,
    PAPER_TARGET,
    PAPER_WORLD_SIZE,
    CollideWith,
    EdgeMode,
    ObstacleField,
    WorldEdges,
    arrivals,
    column_collisions,
    column_distance,
    column_points,
    drone_collisions,
    paper_layout,
    paper_walls,
    random_starts,
)

__all__ = [
    "BACKENDS",
    "PAPER_ARRIVAL_RADIUS",
    "PAPER_COLLISION_DISTANCE",
    "PAPER_START_REGION",
    "PAPER_TARGET",
    "PAPER_WORLD_SIZE",
    "CollideWith",
    "DynamicsBackend",
    "EdgeMode",
    "IdealDynamics",
    "KinematicState",
    "MulticopterDynamics",
    "ObstacleField",
    "WorldEdges",
    "arrivals",
    "column_collisions",
    "column_distance",
    "column_points",
    "drone_collisions",
    "make_dynamics",
    "paper_layout",
    "paper_walls",
    "random_starts",
]
