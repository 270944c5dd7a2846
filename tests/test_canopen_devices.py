"""The CANopen devices without a bus: scripted frames in (DeviceNetwork.feed), the frames they
send kept.  NMT slave states, PDOs only in OPERATIONAL, SDO aborts with their CiA 301 codes,
PDOs of the wrong length, EMCY on a fault, and fuzzed frames that never crash a node."""
import struct

import can
import pytest
from hypothesis import given, settings, strategies as st

from dbc.canopen import Device, DeviceNetwork, NmtState, eds_path
from dbc.canopen import profile as P
from plant import CylinderParams
from plant.canopen import CanopenPlant
from plant.node import PlantModel


class Wire:
    """A bus stand-in: keeps what is sent."""

    def __init__(self):
        self.sent = []

    def send(self, msg):
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def shutdown(self):
        pass

    def of(self, cob):
        return [d for c, d in self.sent if c == cob]


def frame(cob, data):
    return can.Message(arbitration_id=cob, data=bytes(data), is_extended_id=False)


def device(name="encoder", node_id=1, **kw):
    wire = Wire()
    net = DeviceNetwork(wire)
    return Device(net, node_id, eds_path(name), name=name, **kw), net, wire


def sdo_write(net, node_id, index, sub, value, size=4):
    cmd = 0x23 | ((4 - size) << 2)
    net.feed(frame(0x600 + node_id, struct.pack("<BHBI", cmd, index, sub, value & 0xFFFFFFFF)), 0.0)


def sdo_read(net, node_id, index, sub):
    net.feed(frame(0x600 + node_id, struct.pack("<BHBI", 0x40, index, sub, 0)), 0.0)


def answer(wire, node_id):
    """The last SDO response: ('abort', code) or ('ok', value)."""
    d = wire.of(0x580 + node_id)[-1]
    if d[0] == 0x80:
        return "abort", struct.unpack_from("<I", d, 4)[0]
    return "ok", struct.unpack_from("<I", d, 4)[0]


def test_boot_sends_the_boot_up_message_and_enters_pre_operational_then_heartbeats():
    d, net, wire = device()
    d.boot(0.0)
    assert wire.of(0x701) == [b"\x00"] and d.state == NmtState.PRE_OPERATIONAL
    d.tick(0.0)
    d.tick(0.05)                                   # 0x1017 = 100 ms: not yet
    d.tick(0.1)
    assert wire.of(0x701)[1:] == [bytes([127]), bytes([127])]


def test_nmt_to_another_node_or_of_the_wrong_length_is_ignored_broadcast_is_taken():
    d, net, wire = device(node_id=5)
    d.boot(0.0)
    net.feed(frame(0, [0x01, 6]), 0.0)
    net.feed(frame(0, [0x01]), 0.0)
    net.feed(frame(0, [0x01, 5, 0]), 0.0)
    assert d.state == NmtState.PRE_OPERATIONAL
    assert d.stats["nmt_other_node"] == 1 and d.stats["nmt_malformed"] == 2
    net.feed(frame(0, [0x01, 0]), 0.0)
    assert d.state == NmtState.OPERATIONAL
    net.feed(frame(0, [0x82, 5]), 0.0)           # reset communication: boot-up again
    assert d.state == NmtState.PRE_OPERATIONAL and wire.of(0x705).count(b"\x00") == 2


def test_tpdos_only_in_operational_on_sync_by_transmission_type_and_by_event_timer():
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1800, 2, 1, size=1)      # TPDO1 on every SYNC
    assert answer(wire, 1) == ("ok", 0)
    d.set(0x6004, 0, 123456)
    net.feed(frame(0x80, []), 0.0)
    assert wire.of(0x181) == []                  # PRE-OPERATIONAL: no PDO
    net.feed(frame(0, [0x01, 1]), 0.0)
    net.feed(frame(0x80, []), 0.001)
    assert len(wire.of(0x181)) == 1
    assert struct.unpack_from("<i", wire.of(0x181)[0])[0] == 123456   # the value of the dictionary
    d.tick(0.002)
    assert len(wire.of(0x181)) == 1              # not by the timer with a synchronous type
    assert len(wire.of(0x281)) == 1              # TPDO2: 254, its event timer 100 ms
    d.tick(0.05)
    d.tick(0.103)
    assert len(wire.of(0x281)) == 2
    net.feed(frame(0, [0x02, 1]), 0.2)           # STOPPED: nothing
    net.feed(frame(0x80, []), 0.2)
    d.tick(0.5)
    assert len(wire.of(0x181)) == 1 and len(wire.of(0x281)) == 2


@pytest.mark.parametrize("index,sub,value,size,code", [
    (0x1006, 0, 200_000, 4, 0x06090030),         # above the EDS's HighLimit
    (0x6005, 1, 0, 4, 0x06090030),               # below its LowLimit
    (0x1800, 2, 245, 1, 0x06090030),             # a reserved transmission type
    (0x6004, 0, 5, 4, 0x06010002),               # read-only
    (0x1000, 0, 5, 4, 0x06010002),               # const
    (0x5000, 0, 5, 4, 0x06020000),               # absent
    (0x6005, 7, 5, 4, 0x06090011),               # absent sub-index
    (0x1017, 0, 5, 4, 0x06070010),               # 4 bytes for an UNSIGNED16
    (0x1A00, 1, 0x50000020, 4, 0x06020000),      # maps an absent object
    (0x1A00, 1, 0x60050120, 4, 0x06040041),      # maps an object that is not mappable
    (0x1A00, 1, 0x60040010, 4, 0x06040042),      # maps it with the wrong length
])
def test_sdo_write_refused_with_the_cia_301_abort_code(index, sub, value, size, code):
    d, net, wire = device()
    d.boot(0.0)
    if 0x1A00 <= index < 0x1C00:
        unlock_mapping(net, wire, index)
    before = dict(d.node.data_store)
    sdo_write(net, 1, index, sub, value, size)
    assert answer(wire, 1) == ("abort", code)
    assert d.node.data_store == before           # nothing stored


def test_sdo_read_of_an_absent_object_aborts_and_a_short_request_is_counted_not_answered():
    d, net, wire = device()
    d.boot(0.0)
    sdo_read(net, 1, 0x5000, 0)
    assert answer(wire, 1) == ("abort", 0x06020000)
    n = len(wire.of(0x581))
    net.feed(frame(0x601, [0x40, 0x00, 0x10]), 0.0)
    assert len(wire.of(0x581)) == n and d.stats["sdo_malformed"] == 1
    sdo_read(net, 1, 0x1000, 0)
    assert answer(wire, 1) == ("ok", 0x00070196)


def unlock_mapping(net, wire, index, node_id=1):
    """CiA 301's order to change a mapping: the PDO not valid (COB-ID bit 31), sub-index 0 to 0."""
    cob = 0x180 + 0x100 * (index - 0x1A00) + node_id
    sdo_write(net, node_id, index - 0x200, 1, 0x80000000 | cob)
    assert answer(wire, node_id) == ("ok", 0)
    sdo_write(net, node_id, index, 0, 0, size=1)
    assert answer(wire, node_id) == ("ok", 0)


def test_mapping_longer_than_a_frame_is_refused():
    d, net, wire = device()
    d.boot(0.0)
    unlock_mapping(net, wire, 0x1A00)
    for k in range(1, 4):
        sdo_write(net, 1, 0x1A00, k, 0x60040020)
    sdo_write(net, 1, 0x1A00, 0, 3, size=1)     # 96 bits
    assert answer(wire, 1) == ("abort", 0x06040042)


@pytest.fixture(scope="module")
def model_4_2():
    return PlantModel(CylinderParams())


def plant(model):
    wire = Wire()
    p = CanopenPlant(wire, model, "lockstep")
    p.boot(0.0)
    p.net.feed(frame(0, [0x01, 0]), 0.0)
    return p, wire


def test_rpdo_of_the_wrong_length_is_counted_ignored_and_answered_with_emcy(model_4_2):
    p, wire = plant(model_4_2)
    before = p._stored_word()
    p.net.feed(frame(0x202, [0x00]), 0.0)
    p.net.feed(frame(0x202, [0x00, 0x00, 0x00]), 0.0)
    assert p.vt.stats["pdo_wrong_length"] == 2 and p._stored_word() == before
    codes = [struct.unpack_from("<H", d)[0] for d in wire.of(0x82)]
    assert codes == [0x8210, 0x8220]


def test_an_output_without_a_solenoid_is_refused_with_emcy(model_4_2):
    p, wire = plant(model_4_2)
    p.net.feed(frame(0x202, [0b10, 0]), 0.0)     # solenoid 12 of a monostable 4/2
    assert p.stats["outputs_refused"] == 1 and p._stored_word() == 1
    d = wire.of(0x82)[-1]
    assert struct.unpack_from("<H", d)[0] == P.EMCY["not_fitted"] and d[2] & 0x81 == 0x81
    assert p.vt.get(0x1001) & 0x80
    p.net.feed(frame(0x202, [0b0, 0]), 0.0)      # a good one is taken
    assert p._stored_word() == 0


def test_ports_with_supply_and_exhaust_of_one_chamber_both_on_are_refused():
    p, wire = plant(PlantModel(CylinderParams(valve=4)))
    assert p.vt.get(0x2001) == 0x155
    p.net.feed(frame(0x202, [0b0101, 0]), 0.0)   # S1 and E1
    assert p.stats["outputs_refused"] == 1
    assert struct.unpack_from("<H", wire.of(0x82)[-1])[0] == P.EMCY["contradiction"]
    p.net.feed(frame(0x202, [0b1000001, 0]), 0.0)   # S1 and E2: extend (SE)
    assert p._stored_word() == 0b1000001


def test_a_lost_sync_sends_emcy_and_the_next_sync_resets_it():
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1006, 0, 1000)           # 1 ms communication cycle
    net.feed(frame(0, [0x01, 1]), 0.0)
    net.feed(frame(0x80, []), 0.0)
    d.tick(0.001)
    assert wire.of(0x81) == []
    d.tick(0.0016)
    d.tick(0.003)
    d.tick(0.049)                                # a loaded host's jitter, 49 periods late: not lost yet
    assert wire.of(0x81) == []
    d.tick(0.0505)                               # SYNC_LOSS_MIN (50 ms) without a SYNC
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100]
    net.feed(frame(0x80, []), 0.051)
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100, 0x0000]
    assert d.get(0x1001) == 0


def test_a_repeated_event_is_over_at_the_next_good_frame_and_a_sync_loss_after_it_is_reset():
    """A SYNC of the wrong length, then good ones: the length error is over (error reset, 0x1001
    clear), so a SYNC loss after it is reset when the SYNC comes back (review: the length
    error stayed active for good, and after the recovery no reset ever came)."""
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1006, 0, 1000)
    net.feed(frame(0, [0x01, 1]), 0.0)
    net.feed(frame(0x80, [1, 2]), 0.0)            # a SYNC two bytes long
    assert d.get(0x1001) & 0x11 == 0x11
    net.feed(frame(0x80, []), 0.0005)
    codes = lambda: [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)]  # noqa: E731
    assert codes() == [0x8240, 0x0000] and d.get(0x1001) == 0
    d.tick(0.06)                                  # lost
    net.feed(frame(0x80, []), 0.061)              # and back
    assert codes() == [0x8240, 0x0000, 0x8100, 0x0000] and d.get(0x1001) == 0


def test_a_refused_output_is_over_at_the_next_write_the_terminal_takes(model_4_2):
    p, wire = plant(model_4_2)
    p.net.feed(frame(0x202, [0b10, 0]), 0.0)     # solenoid 12 of a monostable 4/2: refused
    p.net.feed(frame(0x202, [0b1, 0]), 0.0)      # a good one
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x82)] == [P.EMCY["not_fitted"], 0x0000]
    assert p.vt.get(0x1001) == 0


_ids = st.sampled_from([0x000, 0x080, 0x081, 0x082, 0x181, 0x202, 0x601, 0x602, 0x603, 0x701, 0x7FF, 0x123])


_fuzzed = {}


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(_ids, st.binary(max_size=8))
                | st.tuples(st.sampled_from([0x601, 0x602, 0x603]), st.binary(min_size=8, max_size=8)), max_size=20))
def test_fuzzed_frames_never_crash_a_node(model_4_2, frames):
    if "plant" not in _fuzzed:
        _fuzzed["plant"] = plant(model_4_2)[0]
    p = _fuzzed["plant"]
    p.net.bus.sent.clear()
    p.net.feed(frame(0, [0x81, 0]), 0.0)         # every example from a reset node, then started
    p.net.feed(frame(0, [0x01, 0]), 0.0)
    for cob, data in frames:
        p.net.feed(frame(cob, data), 0.0)
    # every frame handled, none by the safety net, and none by the library's SDO server's (an
    # exception it caught is answered with the general error 0x08000000)
    assert p.net.counts["refused"] == 0, p.net.reasons
    wire = p.net.bus
    general = [(c, d.hex()) for c, d in wire.sent if 0x581 <= c <= 0x5FF and d[:1] == b"\x80" and d[4:8] == bytes.fromhex("00000008")]
    assert not general, general                  # (seen on the wire: the library's server answers so)
    assert sum(d.stats["sdo_general_error"] for d in p.devices.values()) == 0, p.net.reasons
    p.net.feed(frame(0, [0x80, 0]), 0.0)         # and each node still works: pre-operational, SDO answered
    for name, d in p.devices.items():
        assert d.state == NmtState.PRE_OPERATIONAL
        sdo_read(p.net, d.id, 0x1000, 0)
        assert answer(wire, d.id) == ("ok", d.get(0x1000)), name


def test_node_ids_and_eds_defaults_are_configurable_and_0x6200_is_tpdo1s_event_timer(model_4_2):
    wire = Wire()
    p = CanopenPlant(wire, model_4_2, "realtime", node_ids={"encoder": 10, "valves": 11, "pressures": 12},
                     defaults={"encoder": {(0x6200, 0): 5}, "valves": {(0x1017, 0): 50}})
    p.boot(0.0)
    assert [c for c, d in wire.sent if d == b"\x00"] == [0x70A, 0x70B, 0x70C]
    assert p.enc.get(0x1800, 5) == 5 and p.vt.get(0x1017) == 50
    p.net.feed(frame(0, [0x01, 10]), 0.0)
    for t in (0.0, 0.002, 0.005, 0.0075, 0.010):
        p.enc.tick(t)
    assert len(wire.of(0x18A)) == 3                  # every 5 ms
    p.net.feed(frame(0x60A, struct.pack("<BHBI", 0x2B, 0x6200, 0, 2)), 0.0)
    assert answer(wire, 10) == ("ok", 0) and p.enc.get(0x1800, 5) == 2
    p.net.feed(frame(0x60A, struct.pack("<BHBI", 0x2B, 0x1800, 5, 7)), 0.0)
    assert p.enc.get(0x6200) == 7


def test_a_synchronous_rpdo_acts_at_the_next_sync_an_asynchronous_one_at_once(model_4_2):
    p, wire = plant(model_4_2)
    p.net.feed(frame(0x202, [0, 0]), 0.0)
    assert p._stored_word() == 0                     # 255: at once
    p.net.feed(frame(0, [0x80, 2]), 0.0)              # pre-operational to configure
    p.net.feed(frame(0x602, struct.pack("<BHBI", 0x2F, 0x1400, 2, 0)), 0.0)   # transmission type 0
    assert answer(wire, 2) == ("ok", 0)
    p.net.feed(frame(0, [0x01, 2]), 0.0)
    p.net.feed(frame(0x202, [1, 0]), 0.0)
    assert p._stored_word() == 0                     # waits for the SYNC
    p.net.feed(frame(0x80, []), 0.001)
    assert p._stored_word() == 1


@pytest.mark.parametrize("name", ["encoder", "valves", "pressures"])
def test_the_sdo_server_answers_every_object_of_the_eds(name, model_4_2):
    import canopen
    p, wire = plant(model_4_2)
    d = p.devices[name]
    od = canopen.import_od(eds_path(name), d.id)
    n = 0
    for index in od:
        obj = od[index]
        subs = [0] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.subindices)
        for sub in subs:
            sdo_read(p.net, d.id, index, sub)
            reply = wire.of(0x580 + d.id)[-1]
            assert reply[0] != 0x80, (name, hex(index), sub, hex(struct.unpack_from("<I", reply, 4)[0]))
            n += 1
    assert n == d.stats["sdo_requests"] and n > 10


def test_a_segment_of_no_transfer_is_aborted_not_a_general_error():
    d, net, wire = device()
    d.boot(0.0)
    for cmd in (0x00, 0x01, 0x60, 0x70):           # download and upload segments, no initiate before
        net.feed(frame(0x601, bytes([cmd]) + bytes(7)), 0.0)
        assert answer(wire, 1) == ("abort", 0x05040001)
    assert d.stats["sdo_general_error"] == 0 and d.stats["sdo_out_of_sequence"] == 4
    net.feed(frame(0x601, struct.pack("<BHBI", 0x40, 0x1008, 0, 0)), 0.0)   # a segmented upload still works
    assert wire.of(0x581)[-1][0] == 0x41
    net.feed(frame(0x601, bytes([0x60]) + bytes(7)), 0.0)
    assert wire.of(0x581)[-1][0] & 0xE0 == 0x00


def test_cia_301_pdo_rules_mapping_and_cob_id_only_while_the_pdo_is_not_valid():
    """F7: the reviewer's sequence on an OPERATIONAL encoder with TPDO1 valid was answered OK and
    the next SYNC sent a 4-byte TPDO on 0x185."""
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1800, 2, 1, size=1)        # on every SYNC
    assert answer(wire, 1) == ("ok", 0)
    net.feed(frame(0, [0x01, 1]), 0.0)
    for index, sub, value, size, code in (
            (0x1A00, 0, 0, 1, 0x08000022),          # a mapping of a valid PDO
            (0x1A00, 1, 0x60040020, 4, 0x08000022),
            (0x1800, 1, 0x185, 4, 0x06090030),      # its COB-ID while valid
            (0x1801, 1, 0x701, 4, 0x06090030),      # another id for a valid one (TPDO2 is valid)
    ):
        sdo_write(net, 1, index, sub, value, size)
        assert answer(wire, 1) == ("abort", code), (hex(index), sub)
    net.feed(frame(0x80, []), 0.001)
    assert [len(x) for x in wire.of(0x181)] == [7] and wire.of(0x185) == []   # TPDO1 as it was
    # invalid: the COB-ID changes, the mapping's entries only with sub-index 0 at 0
    sdo_write(net, 1, 0x1800, 1, 0x80000185)
    assert answer(wire, 1) == ("ok", 0)
    sdo_write(net, 1, 0x1A00, 1, 0x60040020)
    assert answer(wire, 1) == ("abort", 0x06040043)     # sub 0 is 3
    sdo_write(net, 1, 0x1A00, 0, 0, size=1)
    assert answer(wire, 1) == ("ok", 0)
    sdo_write(net, 1, 0x1A00, 1, 0x60040020)
    assert answer(wire, 1) == ("ok", 0)
    sdo_write(net, 1, 0x1A00, 0, 4, size=1)
    assert answer(wire, 1) == ("abort", 0x06040043)     # entry 4 is empty
    sdo_write(net, 1, 0x1A00, 0, 1, size=1)
    assert answer(wire, 1) == ("ok", 0)
    for cob, code in ((0x601, 0x06090030), (0x701, 0x06090030), (0x281, 0x06090030), (0x080, 0x06090030),
                      (0x081, 0x06090030), (0x07F, 0x06090030)):
        sdo_write(net, 1, 0x1800, 1, cob)          # restricted, or TPDO2's, the SYNC's, the EMCY's
        assert answer(wire, 1) == ("abort", code), hex(cob)
    for cob in (0x601, 0x701):
        sdo_write(net, 1, 0x1014, 0, cob)           # the EMCY's: valid, so not changed, and restricted
        assert answer(wire, 1)[0] == "abort", hex(cob)
        sdo_write(net, 1, 0x1005, 0, cob)           # the SYNC's
        assert answer(wire, 1) == ("abort", 0x06090030), hex(cob)
    sdo_write(net, 1, 0x1005, 0, 0x185)             # the SYNC on its own TPDO1 (not valid, but its id)
    assert answer(wire, 1) == ("abort", 0x06090030)
    sdo_write(net, 1, 0x1800, 1, 0x185)             # valid again, on its new id: 4 bytes on the next SYNC
    assert answer(wire, 1) == ("ok", 0)
    net.feed(frame(0x80, []), 0.002)
    assert [len(x) for x in wire.of(0x185)] == [4]


def test_sync_jitter_of_a_loaded_host_is_no_sync_loss_and_the_emcy_log_is_bounded(model_4_2):
    """F4: with 0x1006 at the scan period, a SYNC 1.5 periods late sent EMCY 0x8100 and 0x0000 at
    the next: 757 pairs a device in one realtime bench; and the plant kept every EMCY."""
    import random
    from dbc.canopen.device import EMCY_KEPT
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1006, 0, 1000)               # the master's: the 1 ms scan period
    net.feed(frame(0, [0x01, 1]), 0.0)
    rng = random.Random(7)
    t = 0.0
    for _ in range(2000):                            # SYNCs 0.2 .. 20 ms apart, ticked every 0.5 ms
        gap = rng.choice([0.0002, 0.001, 0.001, 0.001, 0.0025, 0.004, 0.008, 0.020])
        end = t + gap
        while t < end:
            t += 0.0005
            d.tick(t)
        net.feed(frame(0x80, []), t)
    assert wire.of(0x81) == [] and d.stats["emcy"] == 0
    d.tick(t + 0.2)                                  # a SYNC really lost: once
    d.tick(t + 0.3)
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100]
    p, wire = plant(model_4_2)
    for _ in range(500):                             # EMCYs by the hundred: counted, the last EMCY_KEPT kept
        p.net.feed(frame(0x202, [0x00]), 0.0)
    rep = p.report()["devices"]["valves"]
    assert rep["emcy_count"] == 500 and len(rep["emcy"]) == EMCY_KEPT and len(wire.of(0x82)) == 500


# -- the EMCY inhibit time (0x1015) ---------------------------------------------------------------
class TimedWire(Wire):
    """A Wire that also notes the time the test says it is at each frame sent."""

    def __init__(self):
        super().__init__()
        self.now = 0.0
        self.times = []

    def send(self, msg):
        super().send(msg)
        self.times.append((msg.arbitration_id, self.now))

    def times_of(self, cob):
        return [t for c, t in self.times if c == cob]


def timed_plant(model, inhibit_100us):
    wire = TimedWire()
    p = CanopenPlant(wire, model, "realtime", defaults={P.VALVES: {(0x1015, 0): inhibit_100us}})
    p.boot(0.0)
    p.net.feed(frame(0, [0x01, 0]), 0.0)
    return p, wire


def test_every_device_has_the_emcy_inhibit_time_unsigned16_rw_default_0_in_its_eds():
    import canopen
    from canopen.objectdictionary import UNSIGNED16
    from eds_utils.core.file_io.read_eds import read_eds
    for name in P.DEVICES:
        od = canopen.import_od(eds_path(name), 1)
        var = od[P.EMCY_INHIBIT.index]
        assert (var.name, var.data_type, var.access_type, var.default, var.pdo_mappable) == \
            ("Inhibit time EMCY", UNSIGNED16, "rw", 0, False), name
        eds, errors = read_eds(eds_path(name))
        assert errors == [] and P.EMCY_INHIBIT.index in eds.indexes, name


def test_the_emcy_inhibit_time_is_read_and_written_over_sdo_as_any_rw_unsigned16():
    d, net, wire = device("valves", node_id=2)
    d.boot(0.0)
    sdo_read(net, 2, 0x1015, 0)
    assert answer(wire, 2) == ("ok", 0) and wire.of(0x582)[-1][0] == 0x4B        # 2 bytes, expedited
    sdo_write(net, 2, 0x1015, 0, 100, size=2)                # PRE-OPERATIONAL, the EMCY valid: taken
    assert answer(wire, 2) == ("ok", 0) and d.get(0x1015) == 100 and d.emcy_inhibit() == pytest.approx(0.01)
    net.feed(frame(0, [0x01, 2]), 0.0)
    sdo_write(net, 2, 0x1015, 0, 0xFFFF, size=2)             # OPERATIONAL: taken (6.5535 s)
    assert answer(wire, 2) == ("ok", 0)
    sdo_read(net, 2, 0x1015, 0)
    assert answer(wire, 2) == ("ok", 0xFFFF)
    for size in (1, 4):                                       # not its length: the library's abort
        sdo_write(net, 2, 0x1015, 0, 5, size=size)
        assert answer(wire, 2) == ("abort", 0x06070010), size
    assert d.get(0x1015) == 0xFFFF
    sdo_write(net, 2, 0x1015, 1, 5, size=2)                   # a VAR has no sub-index 1 (the library
    assert answer(wire, 2) == ("abort", 0x06090011)           # took it, stored beside 0x1015:00)
    sdo_read(net, 2, 0x1015, 1)
    assert answer(wire, 2) == ("abort", 0x06090011)
    assert d.node.data_store[0x1015] == {0: b"\xff\xff"}
    net.feed(frame(0, [0x82, 2]), 0.0)                        # reset communication: the EDS's 0 again
    assert d.get(0x1015) == 0


def test_with_an_inhibit_time_an_emcy_storm_sends_one_emcy_an_inhibit_time_and_counts_the_rest(model_4_2):
    """500 RPDOs of the wrong length, one a millisecond, each an EMCY 0x8210 (once=False), at an
    inhibit time of 10 ms: in the 0.5 s of the storm at most 51 EMCY frames, none sooner than
    10 ms after the one before; EMCY_QUEUE of them wait and go out after it, in order; the rest
    are counted as suppressed, and all 500 as EMCYs."""
    from dbc.canopen.device import EMCY_QUEUE
    p, wire = timed_plant(model_4_2, 100)
    vt = p.vt
    n = 500
    for k in range(n):
        t = k * 1e-3
        wire.now = t
        p.net.feed(frame(0x202, [0x00]), t)       # RPDO1 maps 0x6200:01 and :02 (2 bytes): too short
        vt.tick(t + 0.5e-3)
        wire.now = t + 0.5e-3
    in_storm = wire.times_of(0x82)
    assert len(in_storm) <= 0.5 / 0.01 + 1 and len(in_storm) >= 0.5 / 0.01 - 1, len(in_storm)
    gaps = [b - a for a, b in zip(in_storm, in_storm[1:])]
    assert min(gaps) >= 0.01 - 1e-9, min(gaps)
    assert len(vt._emcy_queue) == EMCY_QUEUE
    t = n * 1e-3
    while t < n * 1e-3 + 0.5:                     # the storm over: the queue drains, one each 10 ms
        t += 1e-3
        wire.now = t
        vt.tick(t)
    codes = [struct.unpack_from("<H", x)[0] for x in wire.of(0x82)]
    assert codes == [0x8210] * len(codes) and len(codes) == len(in_storm) + EMCY_QUEUE
    all_times = wire.times_of(0x82)
    assert min(b - a for a, b in zip(all_times, all_times[1:])) >= 0.01 - 1e-9
    assert vt.stats["emcy"] == n and vt.stats["emcy_frames"] == len(codes)
    assert vt.stats["emcy_suppressed"] == n - len(codes) > 0
    rep = p.report()["devices"]["valves"]
    assert rep["emcy_count"] == n and rep["emcy_suppressed"] == n - len(codes)


def test_an_error_and_its_reset_within_the_inhibit_time_go_out_in_order_and_a_stop_drops_what_waits():
    d, net, wire = device(own_sync=True)
    d.boot(0.0)
    sdo_write(net, 1, 0x1015, 0, 200, size=2)              # 20 ms
    sdo_write(net, 1, 0x1006, 0, 1000)
    net.feed(frame(0, [0x01, 1]), 0.0)
    net.feed(frame(0x80, []), 0.0)
    d.tick(0.1)                                            # SYNC lost: 0x8100 at once
    net.feed(frame(0x80, []), 0.105)                       # back: the reset waits for 0.12
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100]
    d.tick(0.119)
    assert len(wire.of(0x81)) == 1
    d.tick(0.121)
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100, 0x0000]
    net.feed(frame(0x80, b"\x01\x02"), 0.13)               # a SYNC too long: 0x8240, waits for 0.141
    net.feed(frame(0, [0x02, 1]), 0.131)                   # STOPPED: no EMCY (CiA 301), what waited goes
    d.tick(0.2)
    assert len(wire.of(0x81)) == 2 and d.stats["emcy_suppressed"] == 1
    # without an inhibit time every EMCY goes out at once, as before
    net.feed(frame(0, [0x80, 1]), 0.2)                     # PRE-OPERATIONAL: SDO again
    sdo_write(net, 1, 0x1015, 0, 0, size=2)
    assert answer(wire, 1) == ("ok", 0)
    net.feed(frame(0, [0x01, 1]), 0.2)
    for _ in range(3):
        net.feed(frame(0x80, b"\x01\x02"), 0.2)
    assert [struct.unpack_from("<H", x)[0] for x in wire.of(0x81)] == [0x8100, 0x0000] + [0x8240] * 3
