import contextlib
import fcntl
import tempfile

import pytest

from plant import CylinderParams


# -- the machine shared between the test workers ---------------------------------------------
# Under pytest-xdist the tests run in worker processes side by side.  A test marked `timing`
# (its bounds are on wall-clock time: scan periods, timeouts, reaction, a flood's rate) runs
# alone: it takes a readers-writer lock exclusively, every other test shares it, and a turnstile
# lets no new test start while a timing test waits for the running ones to end.  The whole
# protocol of a test is inside (the setup of the module fixtures it is first to use too).
def _lock_paths():
    import os
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    if not run:
        return None                    # one process: nothing runs beside a test
    base = os.path.join(tempfile.gettempdir(), f"pneumohil-tests-{run}")
    return base + ".gate", base + ".lock"


@contextlib.contextmanager
def machine_share(exclusive):
    paths = _lock_paths()
    if paths is None:
        yield
        return
    with open(paths[0], "a") as gate, open(paths[1], "a") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            if not exclusive:
                fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
            if exclusive:
                fcntl.flock(gate, fcntl.LOCK_UN)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    with machine_share(item.get_closest_marker("timing") is not None):
        yield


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
