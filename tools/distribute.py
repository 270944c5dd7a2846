"""Where a table's strokes run: here, or on a ``dask.distributed`` cluster.

A table is a sequence of rounds (every bisection round, every proof step is one batch over the
whole grid, see :mod:`tools.table`); each round's strokes are cut into *tasks* here, and the
tasks of a round run wherever the engine puts them:

* :class:`InlineEngine`: in this process, one task after the other, each on numba's threads;
* :class:`DaskEngine`: on a dask.distributed cluster: an existing one (``tcp://HOST:PORT``,
  started with ``dask scheduler`` and ``dask worker`` on any hosts) or a ``LocalCluster`` of
  worker processes on this host (``local``), bound to 127.0.0.1 and stopped by the code that
  started it.  Dask is imported only here and only when such an engine is made.

**The same bytes wherever the work runs.**  The cut depends on the batch alone (whole
cylinders, at least :data:`TASK_STROKES` strokes a task, as even as they allow), never on the number of workers or on
timing, and every task is the same :func:`plant.simulate_strokes` call wherever it runs; a
stroke's numbers do not depend on the thread that runs it.  So an image made in-process and on
any cluster is the same byte for byte (its metadata's creation time aside), and a task lost
with its worker is simply run again (dask reschedules the tasks of a lost worker).

Workers run numba single-threaded (the cluster's parallelism is its worker processes) and
compile or load the kernels once each (numba's on-disk cache; the first task on a worker pays
for the load).
"""
from __future__ import annotations

import logging
import re
import time
import warnings

import numpy as np

from dbc.errors import ParameterError, PneumohilError

__all__ = ["InlineEngine", "DaskEngine", "make_engine", "split_tasks", "run_task", "TASK_STROKES",
           "SchedulerError"]

log = logging.getLogger(__name__)

#: strokes a task holds at least, per method: >= ~0.5 s of one core's work here in a table's
#: rounds (RK4 at h = 0.1 ms shares the acceleration phase of one cylinder's strokes: ~1-2 ms a
#: stroke; dopri5, which shares the strokes' common start too, ~0.3 ms: 1024 strokes were a
#: median 0.32 s of one thread in the default robust grid; benchmarks/bench_table.py prints the
#: seconds a task took)
TASK_STROKES = {"rk4": 512, "dopri5": 2048}
#: a round ends in SchedulerError when no task of it finished for this long [s] (a task is
#: ~0.5 s of work; a worker's first also loads or compiles the kernels)
STALL_TIMEOUT = 900.0
#: how often a round looks at its scheduler's state while it waits [s]
_POLL = 2.0
_ADDRESS = re.compile(r"^tcp://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):([0-9]{1,5})$")


class SchedulerError(PneumohilError, ConnectionError):
    """The cluster cannot be reached or set up."""

    exit_status = 2


def split_tasks(k: int, n: int, method: str) -> list:
    """Cut n cylinders of k strokes each into contiguous tasks of whole cylinders, as many as
    hold at least TASK_STROKES strokes each and as even as whole cylinders allow (the tasks of a
    round finish together): [(first, stop) cylinder ranges]."""
    m = max(1, min(n, (n * max(k, 1)) // TASK_STROKES.get(method, 512)))
    edges = [(i * n) // m for i in range(m + 1)]
    return [(a, b) for a, b in zip(edges, edges[1:])]


_THREADS_SET = False


def run_task(args):
    """One task: a :func:`plant.simulate_strokes` call, ``(params, x1, x2, direction, y0, solver,
    options, single)``, or a :func:`plant.program.simulate_program` call, ``(params, coords,
    program, direction, y0, solver, options, single)`` (``program`` a :class:`plant.program.Program`
    of that direction, ``coords`` its coordinates a stroke, (n, k)); ``single``: the worker runs
    one thread.  Returns (metrics, y0, y_end, seconds of work)."""
    global _THREADS_SET
    from plant import simulate_strokes
    from plant.program import Program, simulate_program
    params, x1, x2, direction, y0, solver, options, single = args
    if single and not _THREADS_SET:
        import numba
        numba.set_num_threads(1)
        _THREADS_SET = True
    t0 = time.perf_counter()
    if isinstance(x2, Program):
        if x2.direction != direction:
            raise ParameterError(f"a program task of the {direction} stroke holds the {x2.direction} program")
        b = simulate_program(params, x2, x1, solver=solver, options=options, y0=y0)
    else:
        b = simulate_strokes(params, x1, x2, direction, solver=solver, options=options, y0=y0)
    return b.metrics, b.y0, b.y_end, time.perf_counter() - t0


class InlineEngine:
    """The tasks in this process, in order."""

    name = "in-process"
    workers = 0

    def __init__(self, progress=None):
        self.progress = progress
        self.tasks = 0
        self.task_seconds = []

    def map(self, tasks: list) -> list:
        out = []
        for t in tasks:
            out.append(run_task(t + (False,)))
            self.task_seconds.append(out[-1][3])
            self.tasks += 1
            if self.progress:
                self.progress(1)
        return out

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DaskEngine:
    """The tasks on a dask.distributed cluster: ``address`` ``"local"`` starts a LocalCluster of
    ``workers`` processes here (127.0.0.1 only, no dashboard), anything else must be
    ``tcp://HOST:PORT`` of a running scheduler.  A context manager: leaving it closes the client
    and stops a cluster it started (on errors and Ctrl-C too); ``close()`` is safe twice."""

    def __init__(self, address: str, workers: int | None = 2, progress=None, connect_timeout: float = 10.0,
                 stall_timeout: float = STALL_TIMEOUT):
        check_address(address)
        workers = 2 if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 64:
            raise ParameterError(f"--workers must be a whole number in 1..64, got {workers!r}")
        for name, v in (("connect timeout", connect_timeout), ("stall timeout", stall_timeout)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 86_400:
                raise ParameterError(f"the scheduler's {name} must be within 0..86400 s, got {v!r}")
        try:
            import distributed
        except ImportError:
            raise SchedulerError("a scheduler needs dask.distributed: pip install 'pneumohil[dask]'") from None
        # dask.distributed sets its logger to INFO on import and logs the scheduler's and nannies'
        # life there (a closing comm's traceback too): shown with -v (the root logger at INFO),
        # not otherwise, and only while this engine runs (close() puts the level back)
        dlog = logging.getLogger("distributed")
        self._dask_level = dlog.level
        if not logging.getLogger().isEnabledFor(logging.INFO) and dlog.level == logging.INFO:
            dlog.setLevel(logging.WARNING)     # dask's own INFO; a level the user chose is kept
        self.progress = progress
        self.tasks = 0
        self.task_seconds = []
        self.cluster = None
        self.client = None
        self.name = address
        self.connect_timeout = float(connect_timeout)
        self.stall_timeout = float(stall_timeout)
        try:
            if address == "local":
                self.cluster = distributed.LocalCluster(host="127.0.0.1", dashboard_address=None, n_workers=workers,
                                                        threads_per_worker=1, processes=True,
                                                        silence_logs=logging.ERROR, scheduler_port=0)
                self.client = _bounded_client(distributed)(self.cluster, timeout=f"{connect_timeout}s")
            else:
                self.client = _bounded_client(distributed)(address, timeout=f"{connect_timeout}s")
        except BaseException as e:
            self.close()
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                raise
            raise SchedulerError(f"--scheduler {address}: cannot reach the scheduler: {e}") from None
        try:
            # over the connection just made, but a scheduler can go silent after its handshake:
            # bounded like the connection (Client.scheduler_info() waits for ever)
            kw = {"n_workers": -1} if _takes_n_workers(self.client) else {}
            info = self.client.sync(self.client.scheduler.identity, callback_timeout=self.connect_timeout, **kw)
        except BaseException as e:
            self.close()
            if isinstance(e, (KeyboardInterrupt, SystemExit)):
                raise
            raise SchedulerError(f"--scheduler {address}: the scheduler did not say who its workers are within "
                                 f"{connect_timeout:g} s: {e or type(e).__name__}") from None
        self.workers = len(info.get("workers") or {})
        if self.workers == 0:
            self.close()
            raise SchedulerError(f"--scheduler {address}: the scheduler has no workers")

    def map(self, tasks: list) -> list:
        """The tasks' results in task order.  Bounded: a round in which no task finishes for
        ``stall_timeout`` seconds, or whose scheduler is lost, ends in :class:`SchedulerError`
        (dask itself would wait for ever)."""
        from distributed import wait
        with warnings.catch_warnings():
            # a round's tasks carry their strokes' cylinders and states (~125 kB a task): the
            # graph of a big round passes 10 MB, which dask warns of.  Scattering them instead
            # would put them out of the scheduler's reach: a lost worker's data could not be sent
            # again, and its tasks would fail instead of running again.
            warnings.filterwarnings("ignore", message="Sending large graph", category=UserWarning)
            futs = self.client.map(run_task, [t + (True,) for t in tasks], pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        out = [None] * len(tasks)
        pending = set(futs)
        last = time.monotonic()
        try:
            while pending:
                if self.client.status != "running":
                    raise SchedulerError(f"--scheduler {self.name}: lost the scheduler "
                                         f"({len(pending)} of {len(futs)} tasks of the round unfinished)")
                try:
                    done, pending = wait(list(pending), timeout=min(_POLL, self.stall_timeout),
                                         return_when="FIRST_COMPLETED")
                except TimeoutError:
                    if time.monotonic() - last > self.stall_timeout:
                        raise SchedulerError(f"--scheduler {self.name}: no task finished for "
                                             f"{self.stall_timeout:g} s ({len(pending)} of {len(futs)} tasks of "
                                             "the round unfinished)") from None
                    continue
                pending = set(pending)
                for f in done:
                    res = f.result(timeout=self.stall_timeout)
                    out[index[f.key]] = res
                    self.task_seconds.append(res[3])
                    self.tasks += 1
                    if self.progress:
                        self.progress(1)
                last = time.monotonic()
        except TimeoutError:
            raise SchedulerError(f"--scheduler {self.name}: a finished task's result did not arrive within "
                                 f"{self.stall_timeout:g} s") from None
        except BaseException:
            if self.client is not None and self.client.status == "running":
                self.client.cancel(futs)
            raise
        return out

    def pids(self) -> dict:
        """{worker address: process id} (what a test kills)."""
        import os
        return self.client.run(os.getpid)

    def close(self):
        for obj in (self.client, self.cluster):
            if obj is not None:
                try:
                    obj.close()
                except Exception as e:   # closing must not hide the error that ended the run
                    log.debug("closing %s: %s", obj, e)
        self.client = self.cluster = None
        level, self._dask_level = getattr(self, "_dask_level", None), None
        if level is not None:
            logging.getLogger("distributed").setLevel(level)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_CLIENT = None


def _bounded_client(distributed):
    """``distributed.Client`` whose connection is bounded by its ``timeout`` as a whole.

    Since dask/distributed#7698 (2023.4) ``Client(timeout=...)`` and ``distributed.comm.
    timeouts.connect`` bound only the TCP connect: the handshake that follows (``comm.read()``
    in ``distributed.comm.core.connect``) and the reply to ``register-client`` wait for ever, so a
    listener that accepts and never speaks hung ``table generate --scheduler`` past 120 s with
    a 10 s timeout.  The whole attempt, handshake included, is bounded here; on expiry it fails
    as dask's own connect failures do (OSError), so that the client closes itself."""
    global _CLIENT
    if _CLIENT is None:
        import asyncio

        class BoundedClient(distributed.Client):
            async def _ensure_connected(self, timeout=None):
                if timeout is None:
                    return await super()._ensure_connected(timeout=timeout)
                try:
                    return await asyncio.wait_for(super()._ensure_connected(timeout=timeout), timeout)
                except asyncio.TimeoutError:
                    raise OSError(f"no dask handshake within {timeout:g} s (the peer accepted the connection "
                                  "and never answered: not a dask scheduler, or a stuck one)") from None

        _CLIENT = BoundedClient
    return _CLIENT


def _takes_n_workers(client) -> bool:
    import inspect
    return "n_workers" in inspect.signature(client.scheduler_info).parameters


def check_address(address: str) -> None:
    """``local`` or ``tcp://HOST:PORT`` (PORT 1..65535); anything else is refused, naming it."""
    if address == "local":
        return
    m = _ADDRESS.match(address or "")
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise ParameterError(f"--scheduler must be 'local' or tcp://HOST:PORT (a dask scheduler), got {address!r}")


def make_engine(scheduler: str | None, workers: int | None = 2, progress=None):
    """The engine a ``--scheduler`` option asks for (None: in-process)."""
    if scheduler is None:
        return InlineEngine(progress)
    return DaskEngine(scheduler, workers, progress)


def gather_batch(results: list):
    """Concatenate task results in task order: (metrics, y0, y_end)."""
    return (np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results]),
            np.concatenate([r[2] for r in results]))
