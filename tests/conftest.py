import fcntl
import os
import re

import pytest

# The test workers already run side by side on the machine's cores, beside the node processes
# they start: numba's own threads (its OpenMP layer) would only add their synchronisation (one
# process, tests/test_table.py + test_cliff.py: 74.7 s of CPU with 2 threads, 61.5 s with 1, for
# 8 s less wall time).  Set before numba is imported, here and in every process a test starts;
# the kernels give the same bits with any number of threads.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")

from plant import CylinderParams


# -- the machine shared between the test workers ---------------------------------------------
# Under pytest-xdist the tests run in worker processes side by side.  A test marked `timing`
# (its bounds are on wall-clock time: scan periods, timeouts, reaction, a flood's rate) runs
# alone: it takes a readers-writer lock exclusively, every other test shares it, and a turnstile
# lets no new test start while a timing test waits for the running ones to end.  The whole
# protocol of a test is inside (the setup of the module fixtures it is first to use too).  The
# timing tests all go to one worker (an xdist group) and keep the machine from one to the next.
def _lock_paths(config):
    import os
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return None                    # one process: nothing runs beside a test
    # the run's own base directory (a worker's is inside it), which pytest itself rotates away
    base = config._tmp_path_factory.getbasetemp().parent
    return os.path.join(base, "machine.gate"), os.path.join(base, "machine.lock")


class _MachineShare:
    """This worker's hold on the machine: none, shared or exclusive (the turnstile kept too)."""

    def __init__(self):
        self.files = None
        self.exclusive = False

    def take(self, config, exclusive):
        paths = _lock_paths(config)
        if paths is None or self.files is not None:
            return
        gate, lock = open(paths[0], "a"), open(paths[1], "a")
        self.files, self.exclusive = (gate, lock), exclusive
        fcntl.flock(gate, fcntl.LOCK_EX)     # no test starts on another worker while we wait
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        except BaseException:
            self.release()
            raise
        if not exclusive:
            fcntl.flock(gate, fcntl.LOCK_UN)

    def release(self):
        if self.files is None:
            return
        for f in reversed(self.files):       # closing a file drops its lock
            f.close()
        self.files = None


_SHARE = _MachineShare()


#: the kernels compiled before the first test, in two processes at once (the compiler is
#: single-threaded): on a fresh clone that is minutes of work, which would otherwise fall inside
#: the tests (and inside a timing test's hold on the machine, the other worker idle)
WARM_PARTS = (("adaptive",), ("event", "sampled", "timed", "node"))


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    import os
    import subprocess
    import sys
    if hasattr(session.config, "workerinput") or os.environ.get("PNEUMOHIL_NO_WARM"):
        return                           # a worker (the controller warmed up), or asked not to
    procs = [subprocess.Popen([sys.executable, "-m", "plant.warm", *parts], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for parts in WARM_PARTS]
    for p in procs:
        try:
            _, err = p.communicate(timeout=900)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        if p.returncode != 0:            # the tests compile what they need themselves
            sys.stderr.write(f"warning: plant.warm {' '.join(p.args[3:])} failed:\n{err[-2000:]}\n")


def _timing(item):
    return item is not None and item.get_closest_marker("timing") is not None


#: (module, fixture) built once a run through run_cache whose tests run on one worker: a worker
#: that needs it while the other builds it waits for the build, a core idle (the suite's log: the
#: safe_braking tables' setup 92 s on one worker, 74 s of waiting on the other)
SHARED_FIXTURES = {("test_safe_braking", "tables"), ("test_paper", "relation")}


def pytest_collection_modifyitems(config, items):
    # every timing test on one worker (--dist loadgroup), one after another: the machine is
    # taken once for all of them, not once each
    for item in items:
        if _timing(item):
            item.add_marker(pytest.mark.xdist_group("timing"))
            continue
        module = item.module.__name__.rpartition(".")[2] if getattr(item, "module", None) else ""
        for mod, fixture in SHARED_FIXTURES:
            if module == mod and fixture in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(f"{mod}-{fixture}"))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    timing = _timing(item)
    if _SHARE.files is not None and _SHARE.exclusive != timing:
        _SHARE.release()
    _SHARE.take(item.config, timing)
    try:
        yield
    finally:
        # a timing test followed by another keeps the machine; everything else lets go
        if not (timing and _timing(nextitem)):
            _SHARE.release()


class RunCache:
    """What an expensive module fixture makes, made once per test run and shared by the xdist
    workers: pickled in the run's base directory, one lock a key (the second worker waits for the
    first to finish).  Without it a module's table was generated on both workers, and again on a
    worker that left the module for another and came back (pytest tears module fixtures down
    then): three times 28 s for one module's tables.  ``build(directory)`` gets a directory of the
    key's own for the files it makes; what it returns must pickle."""

    def __init__(self, root):
        self.root = root

    def get(self, key: str, build):
        import os
        import pickle
        assert re.fullmatch(r"[A-Za-z0-9_.-]+", key), key
        path = os.path.join(self.root, f"{key}.pickle")
        with open(path + ".lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)          # released when the file closes
            if os.path.exists(path):
                with open(path, "rb") as f:
                    return pickle.load(f)
            files = os.path.join(self.root, f"{key}.files")
            os.makedirs(files, exist_ok=True)
            value = build(files)
            with open(path + ".part", "wb") as f:
                pickle.dump(value, f)
            os.replace(path + ".part", path)          # a half-written pickle is never read
            return value


@pytest.fixture(scope="session")
def run_cache(tmp_path_factory):
    import os
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    os.makedirs(root / "run-cache", exist_ok=True)
    return RunCache(str(root / "run-cache"))


@pytest.fixture(scope="session")
def paper():
    """The paper's cylinder (docs/model.md, 'Parameters (paper defaults)')."""
    return CylinderParams()


import itertools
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

    def clear(self):
        """Forget every frame kept so far (a test's next trial on the same bus)."""
        with self.lock:
            self.frames.clear()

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
