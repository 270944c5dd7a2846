"""The wire as an adversary sends it: malformed datagrams, a relay that must not echo itself.

Every datagram goes to the test's own interface-local group and port (see forge.py)."""
import json
import time
from collections import Counter

import can
import pytest

import dbc
from conftest import bus_args
from forge import MALFORMED, Forger, packed
from tools.processes import NodeProcess, node_command
from tools.relay import Faults, Relay


@pytest.mark.parametrize("name,datagram", MALFORMED, ids=[n for n, _ in MALFORMED])
def test_a_malformed_datagram_is_one_malformed_frame_and_the_next_frame_still_arrives(bus_cfg, name, datagram):
    bus = dbc.open_bus(bus_cfg)
    try:
        with Forger(bus_cfg) as f:
            f.send(datagram)
            frame, why = dbc.recv_frame(bus, 2.0)
            assert frame is None and why, f"{name}: {frame!r}"
            f.send(packed(arbitration_id=0x555, data=b"ok"))
            frame, why = dbc.recv_frame(bus, 2.0)
            assert why is None and frame.arbitration_id == 0x555 and bytes(frame.data) == b"ok"
    finally:
        bus.shutdown()


def test_python_can_itself_raises_on_these_datagrams(bus_cfg):
    """The reason for recv_frame: a bare bus.recv ends a receive loop on the first bad datagram."""
    bus = dbc.open_bus(bus_cfg)
    try:
        with Forger(bus_cfg) as f:
            f.send(MALFORMED[0][1])
            with pytest.raises(can.CanOperationError):
                bus.recv(2.0)
    finally:
        bus.shutdown()


def test_network_counts_every_malformed_datagram_with_its_reason(bus_cfg):
    net = dbc.Network(dbc.open_bus(bus_cfg))
    try:
        with Forger(bus_cfg) as f:
            for _, d in MALFORMED:
                f.send(d)
            f.send(packed(arbitration_id=0x555, data=b""))
        end = time.monotonic() + 5
        while time.monotonic() < end and net.counts["malformed"] + net.counts["unknown"] < len(MALFORMED) + 1:
            net.poll(0.1)
        assert net.counts["malformed"] == len(MALFORMED)
        assert net.counts["unknown"] == 1
        assert sum(net.malformed_reasons.values()) == len(MALFORMED)
        assert any("2^29" in r for r in net.malformed_reasons)
    finally:
        net.shutdown()


NODES = {
    "plant-lockstep": ("plant", "--clock", "lockstep", "--duration", "60"),
    "plant-realtime": ("plant", "--duration", "60"),
    "controller-lockstep": ("firmware_sim", "--clock", "lockstep", "--duration", "60"),
    "controller-realtime": ("firmware_sim", "--duration", "60"),
    "controller-busy-wait": ("firmware_sim", "--busy-wait", "--duration", "60"),
}


@pytest.mark.timing
@pytest.mark.parametrize("node", list(NODES))
def test_each_node_keeps_running_and_counts_every_malformed_datagram(bus_cfg, recorder, tmp_path, node):
    module, *args = NODES[node]
    stats = tmp_path / "stats.json"
    alive_msg = "PlantKinematics" if module == "plant" else "ControllerStatus"
    rounds = 3
    with NodeProcess(node_command(module, *bus_args(bus_cfg), *args, "--stats", str(stats)), node) as p:
        assert recorder.wait(alive_msg, timeout=30), p.stderr
        with Forger(bus_cfg) as f:
            for _ in range(rounds):
                for _, d in MALFORMED:
                    f.send(d)
                    time.sleep(0.002)
        t_after = time.monotonic()
        time.sleep(0.3)
        assert p.alive(), p.stderr
        # still at work: the node sends after the flood (the lockstep plant offers its instant 0,
        # the controller its status)
        assert recorder.wait(alive_msg, lambda r: r.timestamp > t_after + 0.1, timeout=5)
        assert p.stop() in (0, None), p.stderr
    rx = json.loads(stats.read_text())["network"]
    assert rx["received"].get("malformed", 0) == rounds * len(MALFORMED), rx
    assert sum(rx["malformed_reasons"].values()) == rounds * len(MALFORMED)


def _log_counts(path):
    return Counter((m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(path)))


def test_the_relay_forwards_each_frame_exactly_once_counted_by_independent_loggers(bus_cfg, tmp_path):
    a_cfg = bus_cfg
    b_cfg = dbc.BusConfig(channel=a_cfg.channel[:-1] + ("0" if a_cfg.channel[-1] != "0" else "1"),
                          port=a_cfg.port + 1)
    n = 200
    logs = {side: tmp_path / f"{side}.log" for side in "ab"}
    buses = {side: dbc.open_bus(cfg) for side, cfg in (("a", a_cfg), ("b", b_cfg))}
    # witnesses that are not our code: python-can's own Notifier and Logger on each side
    notifiers = {side: can.Notifier(buses[side], [can.Logger(str(logs[side]))], timeout=0.05) for side in "ab"}
    senders = {side: dbc.open_bus(cfg) for side, cfg in (("a", a_cfg), ("b", b_cfg))}
    relay = Relay(a_cfg, b_cfg, Faults()).start()
    try:
        time.sleep(0.2)
        for i in range(n):
            senders["a"].send(can.Message(arbitration_id=0x101, data=i.to_bytes(2, "big"), is_extended_id=False))
            senders["b"].send(can.Message(arbitration_id=0x202, data=i.to_bytes(2, "big"), is_extended_id=False))
            time.sleep(0.001)
        time.sleep(2.0)       # the old relay had echoed each frame ~400 times by now
    finally:
        relay.stop()
        for side in "ab":
            notifiers[side].stop()
            buses[side].shutdown()
            senders[side].shutdown()
    a, b = _log_counts(logs["a"]), _log_counts(logs["b"])
    want_a = {(0x101, i.to_bytes(2, "big")) for i in range(n)}
    want_b = {(0x202, i.to_bytes(2, "big")) for i in range(n)}
    # each side: its own frames once, the other side's frames once, nothing else
    assert set(a) == want_a | want_b and set(b) == want_a | want_b
    assert max(a.values()) == 1 and max(b.values()) == 1
    assert relay.counts["forwarded_to_plant"] == n and relay.counts["forwarded_to_controller"] == n
    assert relay.counts["echo_ignored_to_plant"] == n and relay.counts["echo_ignored_to_controller"] == n


@pytest.mark.timing
def test_the_relay_counts_and_drops_malformed_datagrams_and_keeps_forwarding(bus_cfg):
    a_cfg = bus_cfg
    b_cfg = dbc.BusConfig(channel=a_cfg.channel[:-1] + ("0" if a_cfg.channel[-1] != "0" else "1"),
                          port=a_cfg.port + 1)
    listener = dbc.Network(dbc.open_bus(b_cfg)).start()
    relay = Relay(a_cfg, b_cfg, Faults()).start()
    try:
        time.sleep(0.2)
        with Forger(a_cfg) as f:
            for _, d in MALFORMED:
                f.send(d)
                time.sleep(0.002)
            f.send(packed(arbitration_id=0x555, data=b"after"))
        end = time.monotonic() + 5
        while time.monotonic() < end and listener.counts["unknown"] < 1:
            time.sleep(0.01)
        time.sleep(0.2)
    finally:
        relay.stop()
        listener.shutdown()
    assert relay.counts["malformed_to_plant"] == len(MALFORMED)
    assert relay.counts["forwarded_to_plant"] == 1
    assert listener.counts["unknown"] == 1 and listener.counts["malformed"] == 0


# -- the plant's rule for a valve-command sequence (no bus: scripted frames) -----------------------
def _plant(clock):
    from plant import CylinderParams
    from plant.node import PlantModel, PlantNode
    net = dbc.Network(None, own_names=("PlantKinematics", "PlantPressures", "PlantTemperatures", "PlantStatus"))
    return net, PlantNode(net, PlantModel(CylinderParams()), clock, 1e-3)


def _valve(net, counter, y=1):
    net.inject(can.Message(arbitration_id=0x100, is_extended_id=False, data=dbc.encode(
        "ValveCommand", {"ValveY": y, "Direction": 1, "Phase": 1, "CtrlState": 1, "Lockstep": 1,
                         "ScanCounter": counter & 0xFFFF, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0})))


def test_lockstep_plant_ignores_a_jump_and_answers_the_controller_next_frame():
    net, node = _plant("lockstep")
    for c in range(0, 50):
        _valve(net, c)
    _valve(net, 49 + 200, y=0)                 # a spoofed frame 200 ahead
    _valve(net, 50)                            # the controller goes on
    assert node.stats["steps"] == 51 and node.stats["out_of_sequence"] == 1 and node.stats["resyncs"] == 0
    assert node.last_counter == 50 and node.model.valve == 1.0


def test_lockstep_plant_follows_a_restarted_controller_that_repeats_its_counter():
    net, node = _plant("lockstep")
    for c in range(100, 120):
        _valve(net, c)
    _valve(net, 0)                             # a restarted controller: not answered yet ...
    assert node.stats["steps"] == 20
    _valve(net, 0)                             # ... it resends the same counter: once is a replay,
    assert node.stats["steps"] == 20
    _valve(net, 0)                             # ... a controller waiting for its answer goes on: followed
    _valve(net, 1)
    assert node.stats["steps"] == 22 and node.stats["resyncs"] == 1 and node.last_counter == 1


def test_lockstep_plant_wraps_its_counter():
    net, node = _plant("lockstep")
    for c in range(0xFFF0, 0x10010):
        _valve(net, c)
    assert node.stats["steps"] == 0x20 and node.stats["out_of_sequence"] == 0


@pytest.mark.timing
def test_realtime_plant_drops_a_jumping_frame_and_follows_a_sequence_that_goes_on():
    net, node = _plant("realtime")
    for c in range(10):
        _valve(net, c)
    _valve(net, 12)                            # two lost frames: still the sequence
    _valve(net, 5000, y=0)                     # someone else
    _valve(net, 13)
    applied = [int(node.commands.get().values["ScanCounter"]) for _ in range(node.commands.qsize())]
    assert applied == list(range(10)) + [12, 13] and node.stats["out_of_sequence"] == 1
    _valve(net, 7000)                          # a controller that restarted elsewhere ...
    _valve(net, 7001)                          # ... and goes on from there: followed
    assert [int(node.commands.get().values["ScanCounter"]) for _ in range(node.commands.qsize())] == [7001]
    assert node.stats["resyncs"] == 1


def test_random_iso_tp_frames_on_the_request_id_never_stop_the_controller(tmp_path):
    import random
    import numpy as np
    from firmware_sim import Coordinates, EngineConfig
    from firmware_sim.node import ControllerNode
    from firmware_sim.table import CoordinateTable, pack
    from firmware_sim.flash import FlashBanks
    L = np.array([0.3, 0.5])
    t = CoordinateTable(L, np.array([100.0, 350.0]), np.array([0.4e6, 0.7e6]), np.zeros((2, 2, 2, 4)),
                        metadata={"params": {"x01": 0.01}})
    t.entries[..., 0], t.entries[..., 1] = 0.9 * L[:, None, None], L[:, None, None] - 0.01
    t.entries[..., 2], t.entries[..., 3] = 0.1 * L[:, None, None], 0.01
    FlashBanks(str(tmp_path)).install(pack(t))
    from dbc.face import Command, wrap
    from firmware_sim import FaultCode, State
    net = dbc.Network(None)
    # the input timeout and the watchdog far above what a loaded machine's scan can take: a
    # request that blocked the scan for half a second would still trip them
    node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015),
                          EngineConfig(period=1e-4, spin=0, input_timeout=1.0, watchdog_time=0.5),
                          flash_dir=str(tmp_path), cylinder=(0.4, 250.0, 0.6e6))
    k = 0

    def kinematics():
        """The plant's next frame: the piston moving out of its start slowly (still accelerating)."""
        nonlocal k
        net.inject(dbc.make_message("PlantKinematics", {
            "Position": 10.0 + 0.01 * k, "Velocity": 0.1 if k else 0.0, "EndRetracted": int(k == 0),
            "EndExtended": 0, "Seq": wrap("PlantKinematics", "Seq", k)}))
        k += 1

    kinematics()
    net.inject(dbc.make_message("ControllerCommand", {"Command": int(Command.RUN_CYCLES), "CommandSeq": 1,
                                                      "Cycles": 5, "PayloadMass": 0.0}))
    node.engine.scan()
    assert node.engine.state == State.RUN, node.engine.reported_fault
    rng = random.Random(3)
    states = Counter()
    for i in range(3000):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        if rng.random() < 0.3:       # plausible PCI bytes: single, first, consecutive, flow control
            data = bytes([rng.choice([0x02, 0x10, 0x21, 0x30, 0x07])]) + data[1:]
        net.inject(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=data))
        if i % 10 == 0:
            kinematics()
            node.engine.scan()
            states[node.engine.state] += 1
    for _ in range(5):
        kinematics()
        node.engine.scan()
        states[node.engine.state] += 1
    # in RUN at every scan, never in FAULT, the stroke still under way and the table still active
    assert states == Counter({State.RUN: 305}), states
    assert node.engine.fault == FaultCode.NONE and node.engine.reported_fault == FaultCode.NONE
    assert node.program.busy and node.engine.stats.scans == 306
    assert node.io.table_id == 1 and net.counts["raw"] == 3000
