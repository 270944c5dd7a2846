"""Interoperability: a CANopen master we did not write (the ``canopen`` library's RemoteNodes,
configured only from our EDS files) boots the plant's devices, configures their PDOs over SDO,
reads the encoder's PDOs and commands the valve terminal through a whole stroke."""
import contextlib
import threading

import canopen
import pytest

import dbc
from dbc.canopen import eds_path
from dbc.canopen import profile as P
from plant import CylinderParams, SampledController, simulate_stroke
from plant.canopen import CanopenPlant
from plant.node import PlantModel

pytestmark = pytest.mark.slow


@contextlib.contextmanager
def plant_devices(cfg, clock="lockstep", params=None, **kw):
    """The plant as its CANopen devices, in a thread of this process, on the test's bus."""
    node = CanopenPlant(dbc.open_bus(cfg), PlantModel(params or CylinderParams()), clock, 1e-3, **kw)
    stop = threading.Event()
    t = threading.Thread(target=node.run, args=(stop,), daemon=True)
    t.start()
    try:
        yield node
    finally:
        stop.set()
        t.join(5.0)
        node.__exit__(None, None, None)


@contextlib.contextmanager
def master(cfg):
    """canopen's own Network with RemoteNodes from our EDS files only."""
    net = canopen.Network()
    net.connect(**cfg.kwargs())
    try:
        nodes = {name: net.add_node(P.DEFAULT_NODE_IDS[name], eds_path(name)) for name in P.DEVICES}
        yield net, nodes
    finally:
        net.disconnect()


def boot(net, nodes):
    """Reset every node, wait for the boot-ups, set the PDOs up for lockstep, start them."""
    booted = {name: threading.Event() for name in nodes}
    for name, n in nodes.items():   # (wait_for_bootup one node after the other misses the next one's)
        n.nmt.add_heartbeat_callback(lambda state, e=booted[name]: state == 0 and e.set())
    net.nmt.send_command(0x81)                  # reset node, broadcast
    for name, e in booted.items():
        assert e.wait(5.0), f"no boot-up from the {name}"
    enc, vt, pr = nodes[P.ENCODER], nodes[P.VALVES], nodes[P.PRESSURE]
    for tpdo in (enc.tpdo, pr.tpdo):
        tpdo.read()
        tpdo[1].trans_type = 1                  # on every SYNC
        tpdo.save()
    vt.rpdo.read()
    vt.rpdo[1].trans_type = 255                 # acts on arrival
    vt.rpdo.save()
    net.nmt.send_command(0x01)                  # start, broadcast


class Answers:
    """Counts the encoder's TPDO1 as it arrives (the library's wait_for_reception can miss one
    that arrives before the wait starts)."""

    def __init__(self, pdo):
        self.n = 0
        self.cond = threading.Condition()
        pdo.add_callback(self._got)

    def _got(self, m):
        with self.cond:
            self.n += 1
            self.cond.notify_all()

    def wait_past(self, n, timeout=2.0):
        with self.cond:
            return self.cond.wait_for(lambda: self.n > n, timeout)


def test_canopen_master_from_our_eds_files_drives_a_whole_stroke(bus_cfg):
    with plant_devices(bus_cfg) as plant, master(bus_cfg) as (net, nodes):
        boot(net, nodes)
        enc, vt, pr = nodes[P.ENCODER], nodes[P.VALVES], nodes[P.PRESSURE]
        assert enc.sdo[0x1000].raw == 0x00070196 and vt.sdo[0x1000].raw == 0x000F0191
        assert vt.sdo[0x2000].raw == 0 and vt.sdo[0x2001].raw == 0b1      # a 4/2: one solenoid
        step_nm = enc.sdo[0x6005][1].raw
        got = Answers(enc.tpdo[1])
        out = vt.rpdo[1]["Write output 8-bit.Write outputs 1 to 8"]
        x_mm, arrived, k = [], False, 0
        net.sync.transmit(1)                    # the first SYNC: the instant the plant stands at
        assert got.wait_past(0)
        for k in range(1, 3000):
            x = enc.tpdo[1]["Position value"].raw * step_nm * 1e-6
            x_mm.append(x)
            if enc.tpdo[1]["Area state register.Work area state channel 1"].raw & P.AREA_EXTENDED:
                arrived = True
                break
            out.raw = 1 if 355.0 <= x < 385.0 else 0   # the paper's baseline: ValveY on = braking
            vt.rpdo[1].transmit()
            n = got.n
            net.sync.transmit(k % 240 + 1)
            assert got.wait_past(n), f"no encoder TPDO after SYNC {k}"
        assert arrived, f"the piston did not arrive: x = {x_mm[-1]:.2f} mm after {k} SYNCs"
        assert x_mm[-1] == pytest.approx(390.0, abs=0.5)
        assert min(x_mm) == pytest.approx(10.0, abs=0.5)
        p1, p2, ps = (pr.tpdo[1][i].raw * P.PRESSURE_STEP for i in range(3))
        assert ps == pytest.approx(CylinderParams().pm, abs=100)
        # the impact on the cap, read over SDO, is the sampled simulator's (1 ms scan, no delay)
        assert enc.sdo[0x2001][1].raw >= 1
        ref = simulate_stroke(CylinderParams(), 0.355, 0.385, controller=SampledController(1e-3, 0.0), record=False)

        assert enc.sdo[0x2001][2].raw * 1e-4 == pytest.approx(ref.final_velocity, abs=2e-4)
        assert plant.stats["steps"] == k - 1
