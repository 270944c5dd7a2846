"""Controller states and fault codes, with the transition table (an enum and a dict, no ifs)."""
from __future__ import annotations

from enum import IntEnum

from dbc.errors import PneumohilError

__all__ = ["State", "FaultCode", "Event", "TRANSITIONS", "transition", "TransitionError"]


class State(IntEnum):
    STOP = 0
    RUN = 1
    FAULT = 2


class FaultCode(IntEnum):
    NONE = 0
    WATCHDOG = 1
    INPUT_TIMEOUT = 2
    BAD_INPUT = 3
    TABLE_INVALID = 4
    COMMANDED = 5
    OUT_OF_TABLE = 6
    DEVICE_LOST = 7

    @property
    def meaning(self) -> str:
        return _MEANING[self]


_MEANING = {
    FaultCode.NONE: "no fault",
    FaultCode.WATCHDOG: "watchdog: scan time exceeded the watchdog time on consecutive scans",
    FaultCode.INPUT_TIMEOUT: "input timeout: no plant kinematics frame within the input timeout",
    FaultCode.BAD_INPUT: "bad input: implausible sensor values",
    FaultCode.TABLE_INVALID: "no valid switching-coordinate table",
    FaultCode.COMMANDED: "fault commanded",
    FaultCode.OUT_OF_TABLE: ("the flashed table does not fit this controller: the cylinder (stroke, mass, supply "
                             "pressure) is outside its axes, or it was made for another dead length, valve, scan "
                             "period, cycle or controller (compensating or not), or it promises more than this "
                             "controller's limit (the controller's stats say which)"),
    FaultCode.DEVICE_LOST: ("device lost: a CANopen device's heartbeat did not come within its consumer time, or "
                            "it left OPERATIONAL (the controller's stats name the device)"),
}


class Event(IntEnum):
    START = 0
    STOP = 1
    FAULT = 2
    RESET = 3


class TransitionError(PneumohilError, ValueError):
    """An event that the current state does not accept."""


TRANSITIONS = {
    (State.STOP, Event.START): State.RUN,
    (State.STOP, Event.STOP): State.STOP,
    (State.STOP, Event.FAULT): State.FAULT,
    (State.RUN, Event.START): State.RUN,
    (State.RUN, Event.STOP): State.STOP,
    (State.RUN, Event.FAULT): State.FAULT,
    (State.FAULT, Event.FAULT): State.FAULT,
    (State.FAULT, Event.RESET): State.STOP,
}


def transition(state: State, event: Event) -> State:
    try:
        return TRANSITIONS[state, event]
    except KeyError:
        raise TransitionError(f"{event.name} is not accepted in state {state.name}") from None
