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
