"""The plant as an FMI 2.0 co-simulation FMU, built with pythonfmu (``pneumohil fmu export``).

The FMU is :class:`PlantSlave`: a pythonfmu ``Fmi2Slave`` around :class:`plant.node.PlantModel`,
the plant node's own stepping code.  Each ``doStep`` does what one lockstep scan of the plant
node does: the solenoid inputs are commanded at the communication point (the valve moves as its
type and dead times say, :mod:`plant.valve`), then the model runs to the step's end with its
fixed step and its located impacts (``PlantModel.run_period``).  No second integrator.

The variables:

* **inputs** (Boolean, discrete): the solenoid outputs of the cylinder's valve, named as the
  ValveCommand frame's signals: ``ValveY`` (4/2), ``ValveY`` and ``ValveY2`` (5/2, 5/3),
  ``ValveS1 ValveE1 ValveS2 ValveE2`` and ``ValveX`` with a cross-over (the 2/2 ports);
* **outputs**: ``x v p1 p2 T1 T2 p_supply T_supply`` (SI, continuous), ``end_retracted
  end_extended`` (Boolean), ``air_supply air_vented`` (kg since the start), ``impact_count
  impact_stop`` (Integer; stop 1 retracted, 2 extended) and ``impact_velocity impact_time`` of
  the last impact [m/s], [s];
* **parameters** (fixed, exact): every field of :class:`plant.params.CylinderParams` under its
  own name, in SI with its unit, the preset's value as its start; ``step`` (the integration
  step [s], as ``plant --step``) and ``start_extended`` (the piston starts at the extended stop).

Why a plain pythonfmu FMU fails ``fmpy.validate_fmu`` and what this module does about it: FMI 2.0
gives an output without an ``initial`` attribute the default ``initial="calculated"`` (FMPy's
reader fills the default in), and every output with ``initial`` calculated or approx must be
listed in ``ModelStructure/InitialUnknowns``.  pythonfmu 0.7's ``Fmi2Slave.to_xml`` writes
``ModelStructure/Outputs`` only, never ``InitialUnknowns``: FMPy's check compares the expected set
(all outputs) with the empty one.  Our outputs *are* calculated during initialisation (from the
initial state), so the declaration is right and the structure is what was missing:
:meth:`PlantSlave.to_xml` adds ``InitialUnknowns`` (one ``Unknown`` per output, in the order of
``Outputs``), and with it the ``UnitDefinitions`` that the parameters' ``unit`` attributes refer
to (pythonfmu's ``Real`` has no unit).  Parameters are declared ``variability="fixed"``
(pythonfmu leaves it out, and FMI's default ``continuous`` is illegal for a parameter), inputs
and Boolean/Integer outputs ``discrete``.
"""
from __future__ import annotations

import hashlib
import logging
import math
import shutil
import sys
import tempfile
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from dbc.errors import ParameterError
from dbc.valves import PORTS, VALVE_NAMES
from plant.fmu_map import inputs_of

__all__ = ["SI_UNITS", "MODEL_IDENTIFIER", "OUTPUTS", "model_identifier", "export_fmu", "PlantSlave"]

log = logging.getLogger(__name__)

#: the FMU's model identifier (its binaries are named after it), and with it the name of the
#: Python module the FMU imports, followed by the hash of its start values: pythonfmu imports
#: that module into the one interpreter of the process, so two FMUs of different cylinders in
#: one importer need two names (with one, the second would run the first one's class)
MODEL_IDENTIFIER = "PneumohilPlant"

#: each cylinder parameter's SI unit (FMI unit names): the fields are in SI (plant.params)
SI_UNITS = {
    "k": "1", "R": "J/(kg.K)", "Tm": "K", "Ta": "K", "pm": "Pa", "pa": "Pa", "f1": "m2", "f2": "m2",
    "F1": "m2", "F2": "m2", "x01": "m", "x02": "m", "L": "m", "m": "kg", "P": "N",
    "C1": "m3/(s.Pa)", "C2": "m3/(s.Pa)", "b1": "1", "b2": "1", "m1": "1", "m2": "1",
    "F0": "N", "fc": "N/Pa", "Fs_ratio": "1", "vs": "m/s", "cv": "N.s/m", "alpha": "W/(m2.K)", "Tw": "K",
    "tau_on": "s", "tau_off": "s", "t_open": "s", "valve": None,
    "lc1": "m", "lc2": "m", "fc1": "m2", "fc2": "m2", "fe1": "m2", "fe2": "m2", "fx": "m2",
    "Ce1": "m3/(s.Pa)", "Ce2": "m3/(s.Pa)", "Cx": "m3/(s.Pa)",
}

#: FMI unit name -> exponents of the SI base units (kg, m, s, K)
_BASE = {
    "1": {}, "K": {"K": 1}, "m": {"m": 1}, "m2": {"m": 2}, "kg": {"kg": 1}, "s": {"s": 1},
    "Pa": {"kg": 1, "m": -1, "s": -2}, "N": {"kg": 1, "m": 1, "s": -2}, "m/s": {"m": 1, "s": -1},
    "J/(kg.K)": {"m": 2, "s": -2, "K": -1}, "m3/(s.Pa)": {"kg": -1, "m": 4, "s": 1}, "N/Pa": {"m": 2},
    "N.s/m": {"kg": 1, "s": -1}, "W/(m2.K)": {"kg": 1, "s": -3, "K": -1},
}

#: the outputs: name -> (type, unit, description)
OUTPUTS = {
    "x": ("Real", "m", "piston position (x01 retracted .. L - x01 extended)"),
    "v": ("Real", "m/s", "piston velocity (positive extending)"),
    "p1": ("Real", "Pa", "pressure in chamber 1 (cap side), absolute"),
    "p2": ("Real", "Pa", "pressure in chamber 2 (rod side), absolute"),
    "T1": ("Real", "K", "temperature in chamber 1"),
    "T2": ("Real", "K", "temperature in chamber 2"),
    "p_supply": ("Real", "Pa", "supply pressure, absolute"),
    "T_supply": ("Real", "K", "supply temperature"),
    "end_retracted": ("Boolean", None, "end switch at the retracted stop"),
    "end_extended": ("Boolean", None, "end switch at the extended stop"),
    "air_supply": ("Real", "kg", "air taken from the supply since the start"),
    "air_vented": ("Real", "kg", "air vented to the atmosphere since the start"),
    "impact_count": ("Integer", None, "impacts on a stop since the start"),
    "impact_stop": ("Integer", None, "stop of the last impact: 0 none, 1 retracted, 2 extended"),
    "impact_velocity": ("Real", "m/s", "speed of the last impact"),
    "impact_time": ("Real", "s", "time of the last impact"),
}


def _slave_base():
    """pythonfmu's classes, imported only when an FMU is built or run (the ``fmi`` extra)."""
    try:
        from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real
        from pythonfmu.default_experiment import DefaultExperiment
    except ImportError as e:   # pragma: no cover
        raise ParameterError(f"fmu export needs pythonfmu (pip install -e \".[fmi]\"): {e}") from None
    return Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, DefaultExperiment


(_Boolean, _Causality, _Fmi2Slave, _Variability, _Integer, _Real, _DefaultExperiment) = _slave_base()


class _UnitReal(_Real):
    """pythonfmu's Real with FMI's ``unit`` attribute."""

    def __init__(self, name, unit=None, **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self):
        node = super().to_xml()
        if self.unit is not None:
            node.find("Real").set("unit", self.unit)
        return node


#: the FMU script modules' dicts, one reference an instantiation (:func:`_hold_module_dict`)
_HELD: list = []


def _hold_module_dict(name: str) -> None:
    """pythonfmu 0.7's native wrapper (``findClass`` in PySlaveInstance.cpp) releases the script
    module's dict once more than it holds it, at every instantiation (``Py_DECREF`` of the
    borrowed reference ``PyModule_GetDict`` returns): without this the second or third instance
    of the FMU in one process finds its module emptied or crashes the interpreter.  One
    reference kept here per instantiation gives back what it took (the script keeps one more,
    so that the first release never reaches zero)."""
    mod = sys.modules.get(name)
    if mod is not None:
        _HELD.append(mod.__dict__)


class PlantSlave(_Fmi2Slave):
    """The cylinder as a co-simulation slave.  The FMU's script subclasses it with ``START`` (the
    parameters' SI start values, a :class:`CylinderParams`' fields) filled in."""

    START: dict = {}
    #: the integration step [s] and the stop the piston starts at, as the plant node takes them
    STEP = 1e-4
    START_EXTENDED = False
    description = "pneumohil: a pneumatic cylinder with its valve (plant.node's PlantModel, RK4, located impacts)"
    author = "pneumohil"
    default_experiment = _DefaultExperiment(start_time=0.0, stop_time=2.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        if "logger" in kwargs:      # instantiated by pythonfmu's native wrapper (the builder passes none)
            _hold_module_dict(type(self).__module__)
        from plant.params import PARAM_FIELDS, CylinderParams
        base = CylinderParams(**self.START).validate()
        self._fields = PARAM_FIELDS
        self._valve0 = int(base.valve)
        self._inputs = inputs_of(base.valve, base.crossover)
        for name in PARAM_FIELDS:
            value = getattr(base, name)
            doc = f"cylinder parameter {name} (plant.params.CylinderParams)"
            if name == "valve":
                setattr(self, name, int(value))
                self.register_variable(_Integer(name, causality=_Causality.parameter, variability=_Variability.fixed,
                                                description=doc + f": {', '.join(f'{c} {n}' for c, n in VALVE_NAMES.items())}; "
                                                                  "its solenoid inputs are fixed at export"))
            else:
                setattr(self, name, float(value))
                self.register_variable(_UnitReal(name, unit=SI_UNITS[name], causality=_Causality.parameter,
                                                 variability=_Variability.fixed, description=doc))
        self.step = float(self.STEP)
        self.register_variable(_UnitReal("step", unit="s", causality=_Causality.parameter,
                                         variability=_Variability.fixed,
                                         description="integration step inside a communication step (<= 1e-4 s)"))
        self.start_extended = bool(self.START_EXTENDED)
        self.register_variable(_Boolean("start_extended", causality=_Causality.parameter,
                                        variability=_Variability.fixed,
                                        description="the piston starts at the extended stop (else the retracted)"))
        for name in self._inputs:
            # the solenoids that hold the piston at its start (a directional valve's retract
            # solenoid when it starts retracted); every 2/2 valve closed
            setattr(self, name, name == "ValveY" and not self.START_EXTENDED)
            self.register_variable(_Boolean(name, causality=_Causality.input, variability=_Variability.discrete,
                                            description=f"solenoid output {name} (ValveCommand)"))
        self._model = None
        self._outputs_from(None, base)
        for name, (kind, unit, doc) in OUTPUTS.items():
            if kind == "Real":
                var = _UnitReal(name, unit=unit, causality=_Causality.output, variability=_Variability.continuous,
                                description=doc)
            else:
                cls = _Boolean if kind == "Boolean" else _Integer
                var = cls(name, causality=_Causality.output, variability=_Variability.discrete, description=doc)
            self.register_variable(var)

    # -- the model description ---------------------------------------------------------------
    def to_xml(self, model_options=None):
        root = super().to_xml(model_options or {})
        units = sorted({u for u in SI_UNITS.values() if u} | {u for _, u, _ in OUTPUTS.values() if u} | {"s"})
        defs = Element("UnitDefinitions")
        for u in units:
            SubElement(SubElement(defs, "Unit", name=u), "BaseUnit", {k: str(e) for k, e in _BASE[u].items()})
        cosim = list(root).index(root.find("CoSimulation"))
        root.insert(cosim + 1, defs)
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        initial = SubElement(structure, "InitialUnknowns")
        for unknown in outputs:
            SubElement(initial, "Unknown", index=unknown.get("index"))
        return root

    # -- the simulation ----------------------------------------------------------------------
    def exit_initialization_mode(self):
        from plant.node import PlantModel
        from plant.params import CylinderParams
        params = CylinderParams(**{n: (int(getattr(self, n)) if n == "valve" else float(getattr(self, n)))
                                   for n in self._fields}).validate()
        if inputs_of(params.valve, params.crossover) != self._inputs:
            raise ParameterError(f"valve {params.valve} ({VALVE_NAMES[params.valve]}) needs the solenoid inputs "
                                 f"{', '.join(inputs_of(params.valve, params.crossover))}; this FMU was exported "
                                 f"with {', '.join(self._inputs)}: export it again for that valve")
        self._model = PlantModel(params, h=float(self.step),
                                 direction="retract" if self.start_extended else "extend")
        self._outputs_from(self._model, params)

    def do_step(self, current_time: float, step_size: float) -> bool:
        m = self._model
        if m is None:
            raise RuntimeError("doStep before exitInitializationMode")
        if abs(current_time - m.t) > 1e-9 * max(1.0, abs(m.t)):
            raise RuntimeError(f"doStep at t = {current_time!r} s, the plant is at {m.t!r} s (no rollback)")
        m.run_period(step_size, [(0.0, self._solenoids())])
        self._outputs_from(m, m.params)
        return True

    def _solenoids(self):
        """(ValveY, ValveY2, port state or None), as plant.node's frame decoder hands them on."""
        if self._valve0 == PORTS:
            from dbc.valves import port_state_of_signals
            return (0, 0, port_state_of_signals({s: int(bool(getattr(self, s))) for s in self._inputs}))
        return (int(bool(self.ValveY)), int(bool(getattr(self, "ValveY2", False))), None)

    def _outputs_from(self, m, params) -> None:
        """The outputs now (a kinematics frame's worth: the end switches' held touches are
        reported, then forgotten as the node forgets them when its frame went out)."""
        from plant.layout import MSI, MVE, P1, P2, T1, T2, V, X
        from plant.model import initial_state
        y = m.y if m is not None else initial_state(params, "retract" if self.START_EXTENDED else "extend")
        self.x, self.v = float(y[X]), float(y[V])
        self.p1, self.p2, self.T1, self.T2 = float(y[P1]), float(y[P2]), float(y[T1]), float(y[T2])
        self.p_supply, self.T_supply = float(params.pm), float(params.Tm)
        self.air_supply, self.air_vented = float(y[MSI]), float(y[MVE])
        if m is None:
            self.end_retracted = not self.START_EXTENDED
            self.end_extended = bool(self.START_EXTENDED)
            self.impact_count, self.impact_stop, self.impact_velocity, self.impact_time = 0, 0, 0.0, 0.0
            return
        self.end_retracted, self.end_extended = (bool(s) for s in m.end_switches())
        m.switches_reported()
        self.impact_count = m.impacts
        self.impact_stop = int(m.impact_stop)
        self.impact_velocity = float(m.impact_velocity)
        self.impact_time = float(m.impact_log[-1][0]) if m.impact_log else 0.0


#: the script the FMU carries (resources/PneumohilPlant_<hash>.py): the class with its start values
_SCRIPT = '''"""pneumohil's plant as an FMU: generated by `pneumohil fmu export` (tools/fmu.py).
It needs a Python with pneumohil and pythonfmu installed on the machine that runs it."""
from tools.fmu import PlantSlave

#: pythonfmu 0.7 releases this module's dict once too often at each instantiation: PlantSlave
#: gives a reference back each time, this one keeps the first release off zero
PYTHONFMU_DICT_HELD = True
_DICT = [globals()]


class {name}(PlantSlave):
    START = {start!r}
    STEP = {step!r}
    START_EXTENDED = {extended!r}
'''


def model_identifier(start: dict, step: float, start_extended: bool) -> str:
    """``PneumohilPlant_`` and 10 hex digits of the hash of what the FMU starts from."""
    text = repr((sorted(start.items()), float(step), bool(start_extended)))
    return f"{MODEL_IDENTIFIER}_{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def export_fmu(params, out, step: float = 1e-4, start_extended: bool = False) -> Path:
    """Write the FMU of ``params`` (a :class:`CylinderParams`) to ``out`` (a ``.fmu`` path);
    ``step``: the integration step [s]."""
    from pythonfmu.builder import FmuBuilder
    from plant.params import PARAM_FIELDS
    params.validate()
    if not (isinstance(step, float) and math.isfinite(step) and 0 < step <= 1e-4 + 1e-15):
        raise ParameterError(f"step must be within (0, 0.1] ms, got {step!r} s")
    out = Path(out)
    if out.suffix != ".fmu":
        raise ParameterError(f"--out must name a .fmu file, got {str(out)!r}")
    start = {n: (int(getattr(params, n)) if n == "valve" else float(getattr(params, n))) for n in PARAM_FIELDS}
    ident = model_identifier(start, step, start_extended)
    with tempfile.TemporaryDirectory(prefix="pneumohil-fmu-") as tmp:
        script = Path(tmp) / f"{ident}.py"
        script.write_text(_SCRIPT.format(name=ident, start=start, step=float(step), extended=bool(start_extended)))
        # built aside, then moved into place: a failed build leaves no half-written FMU; the
        # flags: it needs an execution tool (a Python with pneumohil), takes any step size, may
        # be instantiated more than once per process, keeps no FMU state for rollback
        part = Path(tmp) / out.name
        try:
            built = FmuBuilder.build_FMU(script, dest=part, needsExecutionTool=True,
                                         canHandleVariableCommunicationStepSize=True,
                                         canBeInstantiatedOnlyOncePerProcess=False, canGetAndSetFMUstate=False,
                                         canSerializeFMUstate=False)
        finally:
            # the builder imports the script as a top-level module from its folder and leaves
            # both behind: a second export in this process must not find the first one's
            sys.modules.pop(ident, None)
            while tmp in sys.path:
                sys.path.remove(tmp)
        shutil.move(str(built), str(out))
    log.info("FMU written to %s", out)
    return out
