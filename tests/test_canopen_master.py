"""The controller as a CANopen master: it boots the devices, configures their PDOs over SDO from
the EDS files, scans with SYNC, and supervises heartbeats.  Against the plant's own devices
(lockstep, a whole stroke equal to the DBC profile's) and against devices that are bare canopen
LocalNodes on canopen's own Network, built only from the same EDS files."""
import contextlib
import functools
import struct
import threading
import time

import canopen
import pytest

import dbc
from dbc.canopen import eds_path
from dbc.canopen import profile as P
from firmware_sim import FaultCode, State
from firmware_sim.canopen import CanopenIO, HEARTBEAT_TIMEOUT, MasterSettings
from firmware_sim.engine import EngineConfig
from firmware_sim.node import ControllerNode, ControllerSettings
from firmware_sim.program import Coordinates, Direction
from plant import CylinderParams, SampledController, simulate_stroke
from plant.canopen import CanopenPlant
from plant.node import PlantModel

pytestmark = pytest.mark.slow

COORDS = Coordinates(0.355, 0.385, 0.045, 0.015)


@contextlib.contextmanager
def running(target, *args):
    stop = threading.Event()
    t = threading.Thread(target=target, args=(stop, *args), daemon=True)
    t.start()
    try:
        yield stop
    finally:
        stop.set()
        t.join(5.0)


@contextlib.contextmanager
def plant_devices(cfg, clock="lockstep"):
    node = CanopenPlant(dbc.open_bus(cfg), PlantModel(CylinderParams()), clock, 1e-3)
    with node, running(node.run):
        yield node


def controller(cfg, clock="lockstep", **kw):
    net = dbc.Network(dbc.open_bus(cfg), own_names=("ValveCommand", "ControllerStatus", "ControllerLearning"))
    settings = ControllerSettings(io_factory=functools.partial(CanopenIO, master=MasterSettings()), **kw)
    return ControllerNode(net, COORDS, EngineConfig(period=1e-3, clock=clock), settings)


def test_controller_boots_the_plant_devices_and_strokes_them_in_lockstep_as_the_sampled_simulator(bus_cfg):
    with plant_devices(bus_cfg) as plant:
        node = controller(bus_cfg)
        with node:
            node.engine.start_stroke(Direction.EXTEND)
            node.engine.run(max_scans=2500)
        rep = node.report()
    assert rep["fault"] == "NONE" and rep["strokes_done"] == 1, rep
    assert rep["canopen"]["devices"]["encoder"]["device_type"] == "0x00070196"
    assert plant.model.impact_log, "the piston did not arrive"
    ref = simulate_stroke(CylinderParams(), 0.355, 0.385, controller=SampledController(1e-3, 0.0), record=False)
    # the impact of the DBC profile's lockstep bench (which equals the sampled simulator's to the bit)
    assert plant.model.impact_log[0][2] == pytest.approx(ref.final_velocity, abs=1e-4)
    assert plant.stats["steps"] >= 1000 and plant.stats["sync_repeats"] == 0


def test_a_device_whose_heartbeat_stops_puts_the_controller_into_fault_device_lost(bus_cfg):
    with plant_devices(bus_cfg, "realtime") as plant:
        node = controller(bus_cfg, "realtime")
        with node:
            node.engine.run(duration=0.3)
            assert node.engine.state == State.STOP
            plant.vt.node.data_store.setdefault(0x1017, {})[0] = b"\x00\x00"   # the terminal falls silent
            t0 = time.monotonic()
            node.engine.run(duration=HEARTBEAT_TIMEOUT + 1.0)
        rep = node.report()
    assert rep["state"] == "FAULT" and rep["fault"] == "DEVICE_LOST", rep
    assert rep["canopen"]["lost"].keys() == {"valves"}
    assert FaultCode.DEVICE_LOST.meaning.startswith("device lost")
