import pytest

from plant import CylinderParams


@pytest.fixture(scope="session")
def paper():
    """The paper's cylinder (MODEL.md defaults)."""
    return CylinderParams()


import itertools
import os
import threading
import time

import dbc

_bus_counter = itertools.count(1)


@pytest.fixture
def bus_cfg():
    """A private host-local bus (own ff11:: group and port) for one test."""
    n = (os.getpid() * 97 + next(_bus_counter) * 7919) & 0xFFFF
    return dbc.private_bus_config(n)


def bus_args(cfg):
    return ["--channel", cfg.channel, "--port", str(cfg.port)]


class Recorder:
    """Listens on the test bus and keeps every decoded frame with its arrival time."""

    def __init__(self, cfg):
        self.net = dbc.Network(dbc.open_bus(cfg))
        self.frames = []
        self.lock = threading.Lock()
        for m in dbc.database().messages:
            self.net.subscribe(m.name, self._keep)

    def _keep(self, r):
        with self.lock:
            self.frames.append(r)

    def of(self, name):
        with self.lock:
            return [r for r in self.frames if r.name == name]

    def wait(self, name, pred=lambda r: True, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for r in self.of(name):
                if pred(r):
                    return r
            time.sleep(0.002)
        return None

    def send(self, name, signals):
        self.net.send(name, signals)

    def __enter__(self):
        self.net.start()
        return self

    def __exit__(self, *exc):
        self.net.shutdown()


@pytest.fixture
def recorder(bus_cfg):
    with Recorder(bus_cfg) as r:
        yield r


def realtime_envelope(delays=(0.0, 10e-3), slack=0.03):
    """The impact velocities a realtime run of the baseline stroke may show: the sampled
    simulation with the valve reaching between 0 and 10 ms after the scan (the wall clock of a
    loaded 2-core machine), widened by ``slack``.  A controller that does not switch, or
    switches at the wrong place, lands far outside."""
    from plant import CylinderParams, SampledController, simulate_stroke
    v = [simulate_stroke(CylinderParams(), 0.355, 0.385, controller=SampledController(1e-3, d, 1e-5),
                         record=False).final_velocity for d in delays]
    return min(v) - slack, max(v) + slack
