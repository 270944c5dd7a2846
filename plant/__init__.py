"""The plant: the pneumatic cylinder model of MODEL.md, its integrator and the plant CAN node."""
from .params import CylinderParams, ParameterError, from_user_units, to_user_units
from .model import flow_function, port_flow, rhs, chamber_masses, initial_state, net_force, STATE_NAMES
from .simulate import (
    SampledController,
    StrokeResult,
    StrokeBatch,
    CycleResult,
    Trajectory,
    simulate_stroke,
    simulate_strokes,
    simulate_cycle,
    CONTROL_MAP,
)

__all__ = [
    "CylinderParams",
    "ParameterError",
    "from_user_units",
    "to_user_units",
    "flow_function",
    "port_flow",
    "rhs",
    "chamber_masses",
    "initial_state",
    "net_force",
    "STATE_NAMES",
    "SampledController",
    "StrokeResult",
    "StrokeBatch",
    "CycleResult",
    "Trajectory",
    "simulate_stroke",
    "simulate_strokes",
    "simulate_cycle",
    "CONTROL_MAP",
]
