"""The plant: the pneumatic cylinder model of docs/model.md, its integrator and the plant CAN node."""
from .params import CylinderParams, ParameterError, from_user_units, to_user_units  # noqa: F401 (the API)

#: the model and the simulator load numba and compile or load their kernels: imported on first
#: use (PEP 562), so that a command line that only parses its options starts fast
_LAZY = {
    **dict.fromkeys(("flow_function", "port_flow", "rhs", "chamber_masses", "initial_state", "net_force",
                     "STATE_NAMES"), "model"),
    **dict.fromkeys(("SampledController", "StrokeResult", "StrokeBatch", "CycleResult", "Trajectory",
                     "simulate_stroke", "simulate_strokes", "simulate_cycle", "CONTROL_MAP"), "simulate"),
    **dict.fromkeys(("Solver", "StrokeOptions"), "options"),
}


def __getattr__(name):
    import importlib
    import importlib.util
    mod = _LAZY.get(name)
    if mod is None:
        # a submodule (plant.model after a bare ``import plant``, as before the names were lazy)
        if not name.startswith("__") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
            return importlib.import_module(f".{name}", __name__)
        raise AttributeError(f"module 'plant' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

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
    "Solver",
    "StrokeOptions",
]
