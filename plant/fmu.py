"""An FMU as the plant node's plant (``pneumohil plant --fmu FILE [--map FILE.toml]``), through FMPy.

:class:`FmuPlant` stands where :class:`plant.node.PlantModel` stands: the node decodes the valve
frames, steps and publishes exactly as it does for our own model, and the FMU does the physics.
A co-simulation FMU takes one ``doStep`` per scan in lockstep (two when a timestamped edge falls
inside the scan), a realtime run one per stretch of wall clock the node advances; a
model-exchange FMU is integrated by FMPy's solver (CVode, with its state and time events) over
the same stretches, its inputs set in event mode.

The **map** (a TOML file: :mod:`plant.fmu_map`, docs/fmi.md) names which FMU variable carries which
contract signal.  Without a map the FMU's names are those of ``pneumohil fmu export`` (:data:`DEFAULT_MAP`).
Required: the solenoid inputs of the cylinder's valve (:func:`inputs_of`), ``Position`` and
``Velocity``; the rest is optional: an unmapped pressure is sent as the atmosphere's, a
temperature as the atmosphere's, the air as 0, the supply pressure as the cylinder's ``pm``.
Without ``EndRetracted``/``EndExtended`` the node closes the switches from the position (as it
does for its own model), and without ``ImpactCount``/``ImpactVelocity`` it finds the impacts in
the kinematics: a position that reaches a stop's switch band from outside it is an impact, at
the larger speed of the last two communication points (a scan's resolution, not a located
instant).  Everything is checked before the run (:func:`plant.fmu_map.load_fmu`, which also
holds the map's reading).  An FMU that fails during the run (``doStep`` or the solver) raises :class:`FmuError`
naming the call, the time and what the FMU logged.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import shutil
import sys
import threading
import time
import weakref
from collections import deque

import numpy as np

from dbc.errors import ParameterError, PneumohilError
from dbc.face import ImpactStop
from dbc.valves import PORTS, port_signals

from . import valve as VALVE
from .fmu_map import (DEFAULT_MAP, KINDS, OUTPUT_SIGNALS, FmuMap, check_fmu, inputs_of, load_fmu, load_map,
                      read_description)
from .layout import NSTATE, P1, P2, T1, T2, V, X
from .node import PlantModel
from .params import CylinderParams

__all__ = ["FmuError", "FmuPlant", "FmuMap", "DEFAULT_MAP", "OUTPUT_SIGNALS", "inputs_of", "load_map", "load_fmu",
           "check_fmu", "read_description"]

log = logging.getLogger(__name__)

#: FMI 2.0's fmi2Fatal status
_FMI2_FATAL = 4
#: FMUs that returned fmi2Fatal: never called again, never freed (:meth:`FmuPlant.close`)
_FATAL: list = []


class FmuError(PneumohilError, RuntimeError):
    """An FMU failed while it ran (a ``doStep``, the solver, an event); the message names the call,
    the simulated time and what the FMU logged."""


#: an FMU call (a doStep, the solver over a step, setting inputs, reading outputs) that has not
#: returned after this long ends the plant node with exit status 3, naming the call [s]
CALL_TIMEOUT = 10.0
#: the exit status of a plant node whose FMU failed (as an FmuError ends it)
FMU_FAILED = 3


class _Watchdog:
    """One daemon thread that ends the process when an FMU call it was armed for overruns its
    deadline: the message to stderr, then ``os._exit`` (the call holds the main thread; nothing
    else could end it, and its library's state cannot be trusted to unwind)."""

    def __init__(self):
        self._armed = None            #: (deadline [monotonic s], message) or None
        self._thread = None
        self._lock = threading.Lock()

    def arm(self, message: str) -> None:
        self._armed = (time.monotonic() + CALL_TIMEOUT, message)
        if self._thread is None:
            with self._lock:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._watch, name="fmu-watchdog", daemon=True)
                    self._thread.start()

    def disarm(self) -> None:
        self._armed = None

    def _watch(self) -> None:
        while True:
            time.sleep(0.1)
            a = self._armed
            if a is not None and time.monotonic() > a[0]:
                sys.stderr.write(f"error: {a[1]}\n")
                sys.stderr.flush()
                os._exit(FMU_FAILED)


_WATCHDOG = _Watchdog()


# -- the running FMU ------------------------------------------------------------------------------
def _readers(fmu, outputs: dict) -> list:
    """[(get(vrs), vrs, [(signal, its map entry)])]: one FMI call per variable type for all the
    outputs (each call crosses ctypes and, for pythonfmu, the embedded interpreter's lock)."""
    get = {"Real": fmu.getReal, "Boolean": fmu.getBoolean, "Integer": fmu.getInteger,
           "Enumeration": fmu.getInteger}
    groups: dict = {}
    for sig, (e, v) in outputs.items():
        groups.setdefault(v.type, []).append((sig, e, v.valueReference))
    return [(get[t], [vr for _, _, vr in rows], [(sig, e) for sig, e, _ in rows]) for t, rows in groups.items()]


def _setter(fmu, var):
    t = var.type
    if t == "Real":
        return lambda on: fmu.setReal([var.valueReference], [1.0 if on else 0.0])
    if t == "Boolean":
        return lambda on: fmu.setBoolean([var.valueReference], [bool(on)])
    return lambda on: fmu.setInteger([var.valueReference], [1 if on else 0])


class FmuPlant(PlantModel):
    """An FMU in :class:`PlantModel`'s place (the node's stepping, decoding and publishing are
    PlantModel's and the node's own: :meth:`run_period`, :meth:`end_switches` are inherited).
    Close it (or use it as a context manager): the instance is freed and its files removed."""

    def __init__(self, path: str, params: CylinderParams, map_path: str | None = None,
                 direction: str = "extend", instance: str = "plant"):
        from fmpy import extract
        from fmpy.simulation import instantiate_fmu
        self._ld = ld = load_fmu(path, params, map_path)
        self.path = path
        self.params = params
        self.kind = ld.kind
        self.h = ld.fmap.max_step
        self.timed = False                  #: no spool schedule of ours: the FMU has its valve
        self.t = 0.0
        self.y = np.zeros(NSTATE)
        self.impact_log: list[tuple[float, int, float]] = []
        self._touched: dict[int, float] = {}
        self._n_impacts, self._imp_v, self._imp_stop = 0, 0.0, 0
        self._messages: deque = deque(maxlen=8)
        self._me = None
        self.fmu = None
        self._fatal = False             #: the FMU returned fmi2Fatal: it is never called again
        # the solenoids at power-up, as PlantModel's valve: a directional valve's retract
        # solenoid holds the piston at the retracted stop; the 2/2 valves all closed
        self.valve = 0.0 if params.valve == PORTS else 1.0 if direction == "extend" else 0.0
        self._solenoids = {"ValveY": self.valve == 1.0, "ValveY2": False}
        self._unzip = extract(path)
        # its files go at the interpreter's exit at the latest, if nothing closed it before
        self._cleanup = weakref.finalize(self, shutil.rmtree, self._unzip, True)
        _WATCHDOG.arm(f"FMU {path}: instantiating and initialising it did not return within {CALL_TIMEOUT:g} s")
        try:
            # logging on: pythonfmu passes on a Python exception's text only then (the FMU's
            # messages below a warning go to this module's debug log)
            self.fmu = instantiate_fmu(self._unzip, ld.md, KINDS[ld.kind], logger=self._logger, debug_logging=True)
            _hold_pythonfmu_module(self._unzip)
            self._get = dict(ld.outputs)                    #: signal -> (map entry, FMU variable)
            self._readers = _readers(self.fmu, ld.outputs)
            self._set = {sig: _setter(self.fmu, v) for sig, (e, v) in ld.inputs.items()}
            self._initialise(ld)
        except BaseException as e:
            self._fatal = getattr(e, "status", None) == _FMI2_FATAL
            self.close()
            if isinstance(e, (PneumohilError, KeyboardInterrupt)):
                raise
            raise FmuError(f"--fmu {path}: could not be instantiated and initialised: {self._why(e)}") from None
        finally:
            _WATCHDOG.disarm()
        self._read()
        if "Psupply" in self._get:
            # the supply pressure the node publishes (PlantPressures): the FMU's, read once here
            self.params = dataclasses.replace(params, pm=self._supply0)
        self._x_prev, self._v_prev = self.y[X], self.y[V]
        self._stop_prev = self._at_stop(self.y[X])

    # -- FMI ---------------------------------------------------------------------------------
    def _logger(self, component, instance, status, category, message):
        try:
            text = message.decode("utf-8", "replace") if isinstance(message, bytes) else str(message)
        except Exception:   # pragma: no cover - a logger must not raise into the FMU
            text = repr(message)
        if status >= 2:
            self._messages.append(text.strip())
        log.debug("FMU %s: %s", self.path, text)

    def _why(self, e: BaseException) -> str:
        said = "; ".join(" ".join(m.split()) for m in self._messages if m)
        self._messages.clear()
        return f"{e}" + (f" (the FMU said: {said[-600:]})" if said else "")

    def _initialise(self, ld) -> None:
        from fmpy.simulation import apply_start_values
        fmu, md = self.fmu, ld.md
        fmu.setupExperiment(startTime=0.0)
        left = apply_start_values(fmu, md, dict(ld.fmap.start))
        if left:
            raise ParameterError(f"--fmu {self.path}: could not set {', '.join(left)} ([start] of {ld.fmap.source})")
        fmu.enterInitializationMode()
        self._apply_inputs()
        fmu.exitInitializationMode()
        if self.kind == "model-exchange":
            self._me = _ModelExchange(fmu, md, self.h)

    def _apply_inputs(self) -> None:
        if self.params.valve == PORTS:
            sig = port_signals(int(self.valve))
            for name, put in self._set.items():
                put(sig[name])
        else:
            on = self._solenoids
            for name, put in self._set.items():
                put(on[name])

    def _read(self) -> None:
        p = self.params
        y = self.y
        y[P1] = y[P2] = p.pa
        y[T1] = y[T2] = p.Ta
        for get, vrs, rows in self._readers:
            for (sig, e), raw in zip(rows, get(vrs)):
                value = float(raw) * e.scale + e.offset
                if not math.isfinite(value):
                    raise FmuError(f"FMU {self.path}: its output {e.name!r} ({sig}) is {value} at t = {self.t:.6f} s")
                row = OUTPUT_SIGNALS[sig][0]
                if row is not None:
                    y[row] = value
                elif sig == "Psupply":
                    self._supply0 = value
                else:
                    setattr(self, "_out_" + sig, value)

    # -- PlantModel's face -------------------------------------------------------------------
    def advance(self, duration: float) -> None:
        if duration <= 0:
            return
        t0 = self.t
        call = "the model-exchange solver" if self._me is not None else "doStep"
        with self._calling(f"{call} from t = {t0:.6f} s by {duration * 1e3:g} ms"):
            if self._me is not None:
                self._me.advance(t0, t0 + duration)
            else:
                self.fmu.doStep(currentCommunicationPoint=t0, communicationStepSize=duration)
        self.t = t0 + duration
        with self._calling(f"reading its outputs at t = {self.t:.6f} s"):
            self._read()
        self._impacts()

    @contextlib.contextmanager
    def _calling(self, what: str):
        """FMI calls: a failure becomes an FmuError naming ``what`` and what the FMU logged; after
        fmi2Fatal no function of the FMU may be called again (FMI 2.0, 2.1.3), not even
        fmi2FreeInstance (pythonfmu's, after a Python exception, would release its objects twice).
        A call that does not return within :data:`CALL_TIMEOUT` ends the process (:class:`_Watchdog`):
        a thread cannot interrupt a foreign library, nor does a signal's handler run while it holds
        the main thread."""
        _WATCHDOG.arm(f"FMU {self.path}: {what} did not return within {CALL_TIMEOUT:g} s")
        try:
            yield
        except FmuError:
            raise
        except Exception as e:
            if getattr(e, "status", None) == _FMI2_FATAL:
                self._fatal = True
            raise FmuError(f"FMU {self.path}: {what} failed: {self._why(e)}") from None
        finally:
            _WATCHDOG.disarm()

    def command(self, y_retract: int, y_extend: int = 0, ports=None) -> None:
        if self.params.valve == PORTS:
            self.valve = float(0 if ports is None else ports)
        else:
            self.valve = float(VALVE.target_of_solenoids(bool(y_retract), bool(y_extend), self.valve,
                                                         float(self.params.valve)))
        self._solenoids = {"ValveY": bool(y_retract), "ValveY2": bool(y_extend)}
        with self._calling(f"setting its inputs at t = {self.t:.6f} s"):
            if self._me is not None:
                self._me.event(self.t, self._apply_inputs)
            else:
                self._apply_inputs()

    @property
    def impacts(self) -> int:
        return self._n_impacts

    @property
    def impact_velocity(self) -> float:
        return self._imp_v

    @property
    def impact_stop(self) -> int:
        return int(self._imp_stop)

    def end_switches(self) -> tuple[bool, bool]:
        if "EndRetracted" in self._get:
            return bool(self._out_EndRetracted), bool(self._out_EndExtended)
        return super().end_switches()

    # -- impacts -----------------------------------------------------------------------------
    def _at_stop(self, x: float) -> int:
        from ._sampled import END_SWITCH_BAND
        if x <= self.params.x_start + END_SWITCH_BAND:
            return int(ImpactStop.RETRACTED)
        if x >= self.params.x_end - END_SWITCH_BAND:
            return int(ImpactStop.EXTENDED)
        return 0

    def _impacts(self) -> None:
        x, v = float(self.y[X]), float(self.y[V])
        if "ImpactCount" in self._get:
            n = int(round(self._out_ImpactCount))
            if n != self._n_impacts:
                self._n_impacts = n
                self._imp_v = abs(float(self._out_ImpactVelocity))
                if "ImpactStop" in self._get:
                    self._imp_stop = int(round(self._out_ImpactStop))
                else:   # the stop it is at, else the one it was moving towards
                    self._imp_stop = self._at_stop(x) or int(ImpactStop.EXTENDED if self._v_prev > 0
                                                             else ImpactStop.RETRACTED)
                when = float(self._out_ImpactTime) if "ImpactTime" in self._get else self.t
                self._note_impact(when)
        else:
            stop = self._at_stop(x)
            if stop and stop != self._stop_prev:   # reached a stop's band from outside it
                self._n_impacts += 1
                self._imp_v = max(abs(v), abs(self._v_prev))
                self._imp_stop = stop
                self._note_impact(self.t)
            self._stop_prev = stop
        self._x_prev, self._v_prev = x, v

    def _note_impact(self, when: float) -> None:
        self.impact_log.append((when, self._imp_stop, self._imp_v))
        if self._imp_stop:
            self._touched[self._imp_stop] = when

    # -- the end -----------------------------------------------------------------------------
    def close(self) -> None:
        """Terminate and free the instance, remove its extracted files (safe to call twice)."""
        fmu, self.fmu = self.fmu, None
        self._me = None
        if fmu is not None:
            _drop_pythonfmu_state(fmu)
        if fmu is not None and self._fatal:
            # kept, with the callbacks it was given, for as long as the process lives: the
            # library's instance still points at them
            _FATAL.append(fmu)
        elif fmu is not None:
            for call in (fmu.terminate, fmu.freeInstance):
                try:
                    call()
                except Exception as e:   # a failed FMU may refuse to terminate: it is freed anyway
                    log.debug("FMU %s: %s: %s", self.path, call.__name__, e)
        if getattr(self, "_cleanup", None) is not None:
            self._cleanup()

    def __enter__(self) -> "FmuPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: module dicts of pythonfmu FMUs, one entry an instantiation (:func:`_hold_pythonfmu_module`)
_HELD: list = []


def _hold_pythonfmu_module(unzip: str) -> None:
    """pythonfmu 0.7's native wrapper (``findClass``, PySlaveInstance.cpp) releases its script
    module's dict once more than it holds it (``Py_DECREF`` of ``PyModule_GetDict``'s borrowed
    reference) at every instantiation: the second or third instance in one process then finds
    the module emptied ("module has no attribute") or crashes the interpreter.  One reference
    kept here per instantiation gives back what it took.  Our own FMUs do it themselves (their
    script sets ``PYTHONFMU_DICT_HELD``: they may run in any importer)."""
    import sys
    try:
        with open(os.path.join(unzip, "resources", "slavemodule.txt"), encoding="utf-8") as f:
            name = f.read().strip()
    except OSError:
        return                    # not a pythonfmu FMU
    mod = sys.modules.get(name)
    if mod is not None and not getattr(mod, "PYTHONFMU_DICT_HELD", False):
        _HELD.append(mod.__dict__)


def _drop_pythonfmu_state(fmu) -> None:
    """pythonfmu 0.7's Linux wrapper keeps a static ``std::shared_ptr<PyState>`` that its own
    static destructor frees at the process's exit, after which the library's
    ``__attribute__((destructor))`` assigns it nullptr once more: a use after free (valgrind:
    "Invalid read ... in finalizePythonInterpreter", the block freed in __run_exit_handlers) that
    now and then corrupted the heap and aborted the process at its exit (about one run in
    twenty).  The wrapper exports that function: called here, while the process runs, it empties
    the pointer (in a Python host its PyState owns no interpreter: nothing else happens), and the
    two at the exit find it empty.  The next instance makes a new one."""
    fn = getattr(getattr(fmu, "dll", None), "finalizePythonInterpreter", None)
    if fn is None:
        return                    # not a pythonfmu FMU
    try:
        fn()
    except Exception as e:   # pragma: no cover - ctypes raises only on a missing symbol
        log.debug("finalizePythonInterpreter: %s", e)


class _ModelExchange:
    """A model-exchange FMU integrated by FMPy's CVode solver from one instant to the next, its
    time and state events handled as FMPy's own simulateME handles them; inputs change in event
    mode (:meth:`event`)."""

    def __init__(self, fmu, md, max_step: float):
        from fmpy.simulation import Input
        from fmpy.sundials import CVodeSolver
        self.fmu = fmu
        self.needs_completed = bool(md.modelExchange.needsCompletedIntegratorStep)
        self.next_event = math.inf
        self._discrete_update()
        fmu.enterContinuousTimeMode()
        self.solver = CVodeSolver(nx=md.numberOfContinuousStates, nz=md.numberOfEventIndicators,
                                  get_x=fmu.getContinuousStates, set_x=fmu.setContinuousStates,
                                  get_dx=fmu.getDerivatives, get_z=fmu.getEventIndicators,
                                  get_nominals=fmu.getNominalsOfContinuousStates, set_time=fmu.setTime,
                                  input=Input(fmu, md, None), startTime=0.0, maxStep=max_step,
                                  relativeTolerance=1e-8, maxNumSteps=100_000)

    def _discrete_update(self) -> None:
        needed, terminate = True, False
        while needed and not terminate:
            needed, terminate, _, _, defined, t_next = self.fmu.newDiscreteStates()
        if terminate:
            raise FmuError("the FMU asked to terminate (fmi2NewDiscreteStates)")
        self.next_event = t_next if defined else math.inf

    def event(self, t: float, change=None) -> None:
        """An event at t: ``change()`` (the inputs) in event mode, the discrete states updated."""
        fmu = self.fmu
        fmu.enterEventMode()
        if change is not None:
            change()
        self._discrete_update()
        fmu.enterContinuousTimeMode()
        self.solver.reset(t)

    def advance(self, t: float, t_end: float) -> None:
        while t < t_end and not math.isclose(t, t_end, rel_tol=0.0, abs_tol=1e-12):
            target = min(t_end, self.next_event)
            state_event, _, t = self.solver.step(t, target)
            self.fmu.setTime(t)
            step_event = False
            if self.needs_completed:
                step_event, terminate = self.fmu.completedIntegratorStep()
                if terminate:
                    raise FmuError(f"the FMU asked to terminate at t = {t:.6f} s (fmi2CompletedIntegratorStep)")
            time_event = math.isclose(t, self.next_event, rel_tol=0.0, abs_tol=1e-12)
            if state_event or step_event or time_event:
                self.event(t)
