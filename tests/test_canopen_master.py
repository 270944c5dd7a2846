"""The controller as a CANopen master: it boots the devices, configures their PDOs over SDO from
the EDS files, scans with SYNC, and supervises heartbeats.  Against the plant's own devices
(lockstep, a whole stroke equal to the DBC profile's) and against devices that are bare canopen
LocalNodes on canopen's own Network, built only from the same EDS files."""
import contextlib
import functools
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


def controller(cfg, clock="lockstep", input_timeout=0.02, **kw):
    net = dbc.Network(dbc.open_bus(cfg), own_names=("ValveCommand", "ControllerStatus", "ControllerLearning"))
    settings = ControllerSettings(io_factory=functools.partial(CanopenIO, master=MasterSettings()), **kw)
    return ControllerNode(net, COORDS, EngineConfig(period=1e-3, clock=clock, input_timeout=input_timeout), settings)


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
    assert plant.stats["steps"] >= 1000
    # the lockstep map carries the SYNC echo: TPDO1 is 8 bytes
    assert [v.index for v in plant.enc._tpdos[0].map] == [0x6004, 0x6030, 0x6400, P.SYNC_ECHO.index]


def test_a_late_answer_to_a_resent_sync_is_not_taken_for_the_next_one():
    class Echo:
        raw = 0

    io = CanopenIO(dbc.Network(None), lockstep=True)
    io._echo = Echo()
    io._sent_n, io._want = 0, 7
    Echo.raw = 6                    # the answer to the SYNC before, coming late
    io._answer(None)
    assert not io._answered()
    Echo.raw = 7
    io._answer(None)
    assert io._answered()


def test_in_realtime_the_encoders_alive_counter_counts_scan_periods_by_the_syncs_send_times():
    """The encoder answers each SYNC: its sample is as old as the SYNC's instant.  A scan that
    overran by two periods put the next sample three periods after the last one, and the
    counter said one: the learner's arrival (the last two samples' acceleration carried to the
    cap) and the compensation's acceleration took three periods' change in velocity for one
    (the learner measured 0.000 m/s for a plant's 0.028 and stopped learning, 0.158 for 0.176)."""
    io = CanopenIO(dbc.Network(None), lockstep=False)
    io.period = 1e-3
    assert io.seq_interval(1e-3) == 1e-3
    ticks = []
    for t in (10.0, 10.001, 10.002, 10.0052, 10.0059, 10.0061, 10.0075):
        io._sync_sent(t)
        io._answer(None)
        ticks.append(io._answer_tick)
    assert ticks == [0, 1, 2, 5, 6, 7, 8]             # never the same twice (10.0061 rounds to 6)
    lock = CanopenIO(dbc.Network(None), lockstep=True)   # lockstep: one step a scan, as on the DBC profile
    assert lock.seq_interval(1e-3) is None


@pytest.mark.timing
def test_a_device_whose_heartbeat_stops_puts_the_controller_into_fault_device_lost(bus_cfg):
    with plant_devices(bus_cfg, "realtime") as plant:
        node = controller(bus_cfg, "realtime", input_timeout=1.0)
        with node:
            node.engine.run(duration=0.3)
            assert node.engine.state == State.STOP
            node.io.nodes["valves"].sdo[0x1017].raw = 0     # the terminal's heartbeat off: it falls silent
            node.engine.run(duration=HEARTBEAT_TIMEOUT + 1.0)
        rep = node.report()
    assert rep["state"] == "FAULT" and rep["fault"] == "DEVICE_LOST", rep
    assert rep["canopen"]["lost"].keys() == {"valves"}
    assert FaultCode.DEVICE_LOST.meaning.startswith("device lost")


class BareDevices:
    """The three devices as bare canopen LocalNodes on canopen's own Network (its notifier, its
    SDO server, its NMT slave and heartbeat thread), from the same EDS files, with only the glue a
    LocalNode lacks written here: the boot-up after a reset, TPDO1 on SYNC from the dictionary,
    and a cylinder that moves 0.3 mm a SYNC towards extend while ValveY is off, 0.1 mm while it is on."""

    def __init__(self, cfg):
        self.net = canopen.Network()
        self.net.connect(**cfg.kwargs())
        self.nodes = {n: self.net.create_node(P.DEFAULT_NODE_IDS[n], eds_path(n)) for n in P.DEVICES}
        for node in self.nodes.values():
            self.net.subscribe(0, functools.partial(self._nmt, node))
        self.net.subscribe(0x80, self._sync)
        self.x = 0.010
        self.outputs = []
        self.lock = threading.Lock()
        for node in self.nodes.values():
            node.nmt.send_command(0x81)       # power-up: boot-up message
            node.nmt.state = "PRE-OPERATIONAL"

    def _nmt(self, node, can_id, data, ts):
        if len(data) == 2 and data[1] in (0, node.id) and data[0] in (0x81, 0x82):
            node.nmt.send_command(0x81)       # the library stays in INITIALISING: boot up
            node.nmt.state = "PRE-OPERATIONAL"

    def _sync(self, can_id, data, ts):
        enc, vt = self.nodes[P.ENCODER], self.nodes[P.VALVES]
        if enc.nmt.state != "OPERATIONAL":
            return
        with self.lock:
            word = vt.rpdo[1].data[0] if vt.rpdo[1].data else 0
            self.outputs.append(word)
            v = 0.1 if word & 1 else 0.3
            self.x = min(self.x + v * 1e-3, 0.390)
            enc.sdo[0x6004].raw = int(round(self.x * 1e5))
            enc.sdo[0x6030][1].raw = int(v * 1e4)
            enc.sdo[0x6400][1].raw = P.AREA_EXTENDED if self.x >= 0.3899 else 0
            m = enc.tpdo[1]
            m.read()
            for var in m.map:
                var.raw = enc.sdo[var.index].raw if var.subindex == 0 else enc.sdo[var.index][var.subindex].raw
            m.transmit()

    def start_rpdo(self):
        vt = self.nodes[P.VALVES]
        vt.rpdo.read()

    def close(self):
        for node in self.nodes.values():
            node.nmt.stop_heartbeat()
        self.net.disconnect()


def test_controller_drives_bare_canopen_localnodes_built_from_the_eds_files(bus_cfg):
    dev = BareDevices(bus_cfg)
    try:
        # the glue answers in canopen's notifier thread: a loaded machine delays it by tens of ms,
        # and this test is about the protocol, not the timing
        node = controller(bus_cfg, "realtime", input_timeout=1.0)
        with node:
            node.engine.run(duration=0.05)             # boots and configures them
            dev.start_rpdo()                           # the library's LocalNode: its RPDO map read once
            enc = dev.nodes[P.ENCODER]
            assert enc.sdo[0x1800][2].raw == 1 and enc.sdo[0x1A00][0].raw == 3   # configured over SDO
            assert enc.sdo[0x1017].raw == 100 and dev.nodes[P.VALVES].sdo[0x1400][2].raw == 255
            node.engine.start_stroke(Direction.EXTEND)
            for _ in range(50):                        # a stroke is some 1500 SYNCs: however fast they come
                node.engine.run(duration=0.2)
                if node.program.strokes_done:
                    break
        rep = node.report()
    finally:
        dev.close()
    assert rep["fault"] == "NONE" and rep["strokes_done"] == 1, rep
    with dev.lock:
        outs = list(dev.outputs)
    assert 1 in outs and outs[-1] == 0              # braked (ValveY on) and then positioned
    assert dev.x == pytest.approx(0.390)


def test_the_controller_learns_over_canopen_as_over_the_dbc_profile(bus_cfg, tmp_path):
    from firmware_sim.learning import LearnConfig
    with plant_devices(bus_cfg):
        node = controller(bus_cfg, learn=LearnConfig(), stroke_ends=(0.010, 0.390), learned_dir=str(tmp_path))
        with node:
            for n, d in enumerate((Direction.EXTEND, Direction.RETRACT, Direction.EXTEND), 1):
                assert node.engine.start_stroke(d)
                node.engine.run(max_scans=2500 * n)       # (the scans since the start)
        rep = node.report()
    assert rep["fault"] == "NONE" and rep["strokes_done"] == 3, rep
    hist = rep["learning"]["history"]
    print([(h["direction"], h["correction_mm"], h["arrival_m_s"], h["next_correction_mm"]) for h in hist])
    assert [h["direction"] for h in hist] == ["extend", "retract", "extend"]
    assert all(0.0 < h["arrival_m_s"] < 1.0 for h in hist)        # measured from the encoder's samples
    # something is learned: the second extend brakes where the first one's arrival moved it, and
    # the move is towards the target (a faster arrival than aimed at: braking earlier, and back)
    first, again = hist[0], hist[2]
    assert first["next_correction_mm"] != first["correction_mm"]
    assert again["correction_mm"] == pytest.approx(first["next_correction_mm"], abs=1e-9)
    target = LearnConfig().target
    assert abs(again["arrival_m_s"] - target) < abs(first["arrival_m_s"] - target)
    assert rep["learning"]["record"]["stored"]
