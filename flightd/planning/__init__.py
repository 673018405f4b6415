"""Distributed PSO surround planning (paper eqs. 21–25). Pure numpy, no I/O."""

from flightd.planning.pso import DistanceCost, SwarmSettings, SwarmSolver
from flightd.planning.surround import (
    PlannerParams,
    PlanOutput,
    SurroundPlanner,
    max_formation_size,
    planner_param_violations,
)

__all__ = [
    "DistanceCost",
    "PlanOutput",
    "PlannerParams",
    "SurroundPlanner",
    "SwarmSettings",
    "SwarmSolver",
    "max_formation_size",
    "planner_param_violations",
]
