"""The controller: a PLC-style cyclic-scan emulator holding the control map and coordinates.

It knows the plant only through frames (imports ``dbc``, never ``plant``).
"""
from .engine import EngineConfig, ScanEngine, ScanStats, RealtimeClock, LockstepClock, CLOCKS
from .program import ControlProgram, Coordinates, Direction, Phase, InputImage, OutputImage, CONTROL_MAP, phase_of
from .states import State, FaultCode, Event, TRANSITIONS, transition, TransitionError

__all__ = [
    "EngineConfig", "ScanEngine", "ScanStats", "RealtimeClock", "LockstepClock", "CLOCKS",
    "ControlProgram", "Coordinates", "Direction", "Phase", "InputImage", "OutputImage",
    "CONTROL_MAP", "phase_of", "State", "FaultCode", "Event", "TRANSITIONS", "transition",
    "TransitionError",
]
