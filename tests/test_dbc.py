"""The CAN contract: DBC round trips, resolutions, strictness, bus load, bus options."""
import socket

import can
import pytest
from hypothesis import given, settings, strategies as st

import dbc
import dbc.codec
from dbc import BusConfig, DecodeError, EncodeError, bus_load, frame_bits_worst_case


def _values(msg, pick):
    out = {}
    for s in msg.signals:
        lo, hi = s.minimum, s.maximum
        v = pick(lo, hi)
        out[s.name] = round(v / s.scale) * s.scale + s.offset if s.scale != 1 else int(round(v))
    return out


@pytest.mark.parametrize("name", [m.name for m in dbc.database().messages])
@pytest.mark.parametrize("where", ["min", "max", "mid"])
def test_every_message_round_trips(name, where):
    msg = dbc.message(name)
    pick = {"min": lambda a, b: a, "max": lambda a, b: b, "mid": lambda a, b: (a + b) / 2}[where]
    values = _values(msg, pick)
    data = dbc.encode(name, values)
    assert len(data) == msg.length
    back = dbc.decode(name, data)
    for k, v in values.items():
        assert back[k] == pytest.approx(v, abs=msg.get_signal_by_name(k).scale / 2)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([m.name for m in dbc.database().messages]), st.data())
def test_random_in_range_values_round_trip(name, data):
    msg = dbc.message(name)
    values = {}
    for s in msg.signals:
        raw_lo = round((s.minimum - s.offset) / s.scale)
        raw_hi = round((s.maximum - s.offset) / s.scale)
        raw = data.draw(st.integers(raw_lo, raw_hi))
        values[s.name] = raw * s.scale + s.offset if s.scale != 1 else raw
    back = dbc.decode(name, dbc.encode(name, values))
    for s in msg.signals:
        assert back[s.name] == pytest.approx(values[s.name], abs=s.scale / 2)


def test_position_has_0_01_mm_resolution_and_room_for_2_m():
    pos = dbc.message("PlantKinematics").get_signal_by_name("Position")
    assert pos.unit == "mm" and pos.scale <= 0.01 and pos.maximum >= 2000.0
    back = dbc.decode("PlantKinematics", dbc.encode("PlantKinematics", {
        "Position": 1999.99, "Velocity": 0.0, "EndRetracted": 0, "EndExtended": 0, "Seq": 0}))
    assert back["Position"] == pytest.approx(1999.99, abs=0.005)


#: the units a signal of the contract may carry
UNITS = {"mm", "m/s", "MPa", "K", "kg", "s", "ms", "us"}


def _documented_frames():
    """{message: (frame id, sender, cycle [ms], 0 = on an event only)} of docs/can.md's table."""
    import os
    import re
    doc = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "can.md")
    out = {}
    for line in open(doc, encoding="utf-8"):
        m = re.match(r"\| (0x[0-9A-Fa-f]+) \| (\w+) \| (\w+) \| ([^|]+) \|", line)
        if m:
            cycle = 0 if m.group(4).strip() == "event" else int(re.search(r"(\d+) ms", m.group(4)).group(1))
            out[m.group(2)] = (int(m.group(1), 16), m.group(3), cycle)
    return out


def test_every_message_has_units_ranges_and_a_cycle_time_attribute():
    documented = _documented_frames()
    assert set(documented) == {m.name for m in dbc.database().messages}, documented
    for m in dbc.database().messages:
        assert "GenMsgCycleTime" in m.dbc.attributes, m.name
        # the cycle (and id, sender) the documentation states: 0 for an event-only message
        assert (m.frame_id, m.senders[0], m.dbc.attributes["GenMsgCycleTime"].value) == documented[m.name], m.name
        for s in m.signals:
            where = (m.name, s.name)
            # units: every scaled (physical) signal has one, and only units of the set; a signal
            # without one is a count, a flag, a counter or an enumeration: whole raw values
            if s.unit:
                assert s.unit in UNITS, (where, s.unit)
            else:
                assert s.scale == 1 and s.offset == 0 and s.minimum >= 0, where
            if s.scale != 1 or s.offset != 0:
                assert s.unit, f"{where}: a scaled signal without a unit"
            # ranges: stated, not empty, and representable in the signal's raw field
            assert s.minimum is not None and s.maximum is not None, where
            assert s.minimum < s.maximum, where
            raw_lo, raw_hi = ((v - s.offset) / s.scale for v in (s.minimum, s.maximum))
            lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
            assert lo <= round(raw_lo) and round(raw_hi) <= hi, (where, raw_lo, raw_hi, s.length)
    units = {(m.name, s.name): s.unit for m in dbc.database().messages for s in m.signals}
    assert units[("PlantKinematics", "Position")] == "mm" and units[("PlantKinematics", "Velocity")] == "m/s"
    assert units[("PlantPressures", "P1")] == "MPa" and units[("PlantTemperatures", "T1")] == "K"
    assert units[("ValveCommand", "EdgeOffset")] == "us" and units[("PlantAir", "SupplyAir")] == "kg"
    assert units[("ControllerStatus", "MaxScanTime")] == "ms" and units[("PlantStatus", "SimTime")] == "s"


def test_encoding_is_strict():
    with pytest.raises(EncodeError, match="Position"):
        dbc.encode("PlantKinematics", {"Position": -1.0, "Velocity": 0, "EndRetracted": 0,
                                       "EndExtended": 0, "Seq": 0})
    with pytest.raises(EncodeError, match="ValveCommand"):
        dbc.encode("ValveCommand", {"ValveY": 2, "Direction": 1, "Phase": 1, "CtrlState": 1,
                                    "Lockstep": 0, "ScanCounter": 1, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0})


def test_decoding_refuses_wrong_length_and_unknown_ids():
    with pytest.raises(DecodeError, match="DLC was 2 but it should be 6"):
        dbc.decode("ValveCommand", b"\x00\x00")
    with pytest.raises(DecodeError, match="unknown frame id 0x7FF"):
        dbc.decode_message(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))


def test_frame_bits_worst_case_known_values():
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(0) == 55
    assert frame_bits_worst_case(8, extended=True) == 160
    with pytest.raises(ValueError, match="DLC was 9"):
        frame_bits_worst_case(9)


def test_bus_load_at_500_kbit_at_a_1_ms_scan():
    load = bus_load(500_000)
    assert 0.53 < load["total"] < 0.59     # 56.1 % with worst-case stuffing at a 1 ms scan
    # and a 0.5 ms scan would not fit classic CAN at 500 kbit/s
    assert bus_load(500_000, {"ValveCommand": 0.5, "PlantKinematics": 0.5})["total"] > 0.5


def test_default_bus_is_host_local():
    kw = BusConfig().kwargs()
    assert kw["interface"] == "udp_multicast" and kw["hop_limit"] == 0
    assert kw["channel"].startswith("ff11:")
    with pytest.raises(ValueError, match="interface-local"):
        BusConfig(channel="ff15::1").kwargs()
    with pytest.raises(ValueError, match="interface-local"):
        BusConfig(channel="239.1.2.3").kwargs()


def test_socketcan_options_pass_straight_through():
    kw = BusConfig(interface="socketcan", channel="vcan0", bitrate=500000).kwargs()
    assert kw == {"interface": "socketcan", "channel": "vcan0", "bitrate": 500000}


def test_frames_cross_the_embedded_bus():
    cfg = dbc.private_bus_config()
    with dbc.open_bus(cfg) as a, dbc.open_bus(cfg) as b:
        a.send(dbc.make_message("ValveCommand", {"ValveY": 1, "Direction": 1, "Phase": 2, "CtrlState": 1,
                                                 "Lockstep": 0, "ScanCounter": 42, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0}))
        frame = b.recv(2.0)
    assert frame is not None
    name, values = dbc.decode_message(frame)
    assert name == "ValveCommand" and values["ScanCounter"] == 42 and values["ValveY"] == 1


@pytest.mark.skipif(not hasattr(socket, "AF_CAN"), reason="no SocketCAN (AF_CAN) on this kernel")
def test_socketcan_vcan0_round_trip():  # pragma: no cover - needs a Linux host with vcan0
    try:
        a = dbc.open_bus(BusConfig(interface="socketcan", channel="vcan0"))
    except (OSError, can.CanError) as e:
        pytest.skip(f"vcan0 not available: {e}")
    with a, dbc.open_bus(BusConfig(interface="socketcan", channel="vcan0")) as b:
        a.send(dbc.make_message("PlantTemperatures", {"T1": 293.0, "T2": 293.0, "Seq": 1}))
        assert dbc.decode_message(b.recv(2.0))[0] == "PlantTemperatures"


# -- the compiled codec must be cantools, only faster ------------------------------------------
_FAST = [m.name for m in dbc.database().messages if dbc.codec.fast_codec(m) is not None]


def test_every_project_message_has_a_fast_codec():
    assert sorted(_FAST) == sorted(m.name for m in dbc.database().messages)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_FAST), st.data())
def test_fast_codec_encodes_exactly_as_cantools(name, data):
    msg = dbc.message(name)
    fast = dbc.codec.fast_codec(msg)
    values = {}
    for s in msg.signals:
        # anything from a little below the minimum to a little above the maximum, floats too
        span = (s.maximum - s.minimum) or 1.0
        values[s.name] = data.draw(st.one_of(
            st.floats(s.minimum - 0.01 * span, s.maximum + 0.01 * span, allow_nan=False),
            st.integers(int(s.minimum) - 2, int(s.maximum) + 2)))
    try:
        want = bytes(msg.encode(values, scaling=True, strict=True))
    except Exception:
        want = None
    try:
        got = fast.encode(values)
    except (KeyError, ValueError):
        got = None
    assert got == want, values


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_FAST), st.data())
def test_fast_codec_decodes_exactly_as_cantools(name, data):
    msg = dbc.message(name)
    fast = dbc.codec.fast_codec(msg)
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    want = msg.decode(payload, decode_choices=False, scaling=True)
    in_range = all(s.minimum - 1e-9 <= want[s.name] <= s.maximum + 1e-9 for s in msg.signals)
    if in_range:
        got = fast.decode(payload)
        assert got == want and all(type(got[k]) is type(want[k]) for k in want)
    else:
        with pytest.raises(ValueError):
            fast.decode(payload)


def test_fast_codec_names_the_signal_and_keeps_choice_names():
    fast = dbc.codec.fast_codec(dbc.message("ValveCommand"))
    good = {"ValveY": 1, "Direction": 1, "Phase": 2, "CtrlState": 1, "Lockstep": 0, "ScanCounter": 7, "ValveY2": 0, "ValveS1": 0, "ValveE1": 0, "ValveS2": 0, "ValveE2": 0, "ValveX": 0, "EdgeOffset": 0}
    with pytest.raises(KeyError, match="ScanCounter"):
        fast.encode({k: v for k, v in good.items() if k != "ScanCounter"})
    with pytest.raises(KeyError, match="Typo"):
        fast.encode({**good, "Typo": 1})
    with pytest.raises(ValueError, match="ScanCounter"):
        fast.encode({**good, "ScanCounter": 70000})
    named = {**good, "Direction": "Extend", "Phase": "Braking", "CtrlState": "RUN"}
    assert fast.encode(named) == fast.encode(good)


def test_buses_get_a_receive_buffer_for_bursts(bus_cfg):
    """A recorder busy for 10 ms in a lockstep run must not lose frames to a 200 kB buffer."""
    try:
        rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
    except OSError:
        pytest.skip("no /proc/sys/net/core/rmem_max")
    bus = dbc.open_bus(bus_cfg)
    try:
        granted = dbc.bus.enlarge_receive_buffer(bus)
        assert granted is not None and granted >= min(dbc.bus.RECEIVE_BUFFER, rmem_max)
    finally:
        bus.shutdown()
