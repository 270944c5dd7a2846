"""FMI (docs/fmi.md): the plant exported as an FMU (pythonfmu), checked and run by FMPy; any FMU as
the plant node's plant, co-simulation and model exchange; bad FMUs refused by name."""
import json
import os
import re
import shutil
import subprocess
import zipfile

import numpy as np
import pytest

from dbc.errors import ParameterError
from plant import CylinderParams
from plant.layout import NSTATE, V, X
from plant.params import PARAM_FIELDS
from plant.presets import preset, user_values

# the fmi extra is in the test extra: a machine without it fails here, it does not skip
import fmpy
from fmpy import read_model_description
from fmpy.simulation import instantiate_fmu, simulate_fmu
from fmpy.validation import validate_fmu

from plant.fmu import FmuError, FmuPlant, check_fmu, load_fmu
from tools.cli import main

#: the real-hardware preset of these tests: a real 4/2 valve (ISO 6358 lines, 12/18 ms dead
#: times, 4 ms spool travel)
HARDWARE = "paper-valve"


# -- fixtures: every FMU built once a run (tests/conftest.py's RunCache) -------------------------
def _export(run_cache, key, params):
    from tools.fmu import export_fmu

    def build(d):
        return str(export_fmu(params, os.path.join(d, "plant.fmu")))
    return run_cache.get(key, build)


@pytest.fixture(scope="session")
def paper_fmu(run_cache):
    return _export(run_cache, "fmi-paper", CylinderParams())


@pytest.fixture(scope="session")
def hardware_fmu(run_cache):
    return _export(run_cache, "fmi-hardware", preset(HARDWARE))


#: an independent co-simulation FMU: a mass between two stops, a spring and a damper, pushed by a
#: force whose sign the solenoid sets; in mm, its own names, its own integrator; no end switches
#: nor impacts of its own (the node finds them); `fail_at` > 0 makes doStep fail from then on
SPRING_SCRIPT = '''
from pythonfmu import Boolean, Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class Spring(Fmi2Slave):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.mass, self.k_spring, self.c_damp, self.force = 20.0, 300.0, 150.0, 600.0
        self.rest_mm, self.lo_mm, self.hi_mm, self.fail_at = 200.0, 10.0, 390.0, 0.0
        for name in ("mass", "k_spring", "c_damp", "force", "rest_mm", "lo_mm", "hi_mm", "fail_at"):
            self.register_variable(Real(name, causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))
        self.push = True
        self.register_variable(Boolean("push", causality=Fmi2Causality.input, variability=Fmi2Variability.discrete))
        self.pos_mm, self.vel_mm_s = 10.0, 0.0
        self.register_variable(Real("pos_mm", causality=Fmi2Causality.output))
        self.register_variable(Real("vel_mm_s", causality=Fmi2Causality.output))

    def exit_initialization_mode(self):
        self.pos_mm, self.vel_mm_s = self.lo_mm, 0.0

    def do_step(self, t, dt):
        if self.fail_at > 0 and t + dt >= self.fail_at:
            raise RuntimeError("spring broke")
        n = max(1, int(round(dt / 1e-5)))
        h = dt / n
        x, v = self.pos_mm * 1e-3, self.vel_mm_s * 1e-3
        lo, hi = self.lo_mm * 1e-3, self.hi_mm * 1e-3
        for _ in range(n):
            f = (-self.force if self.push else self.force) - self.k_spring * (x - self.rest_mm * 1e-3) - self.c_damp * v
            v += h * f / self.mass
            x += h * v
            if x <= lo:
                x, v = lo, max(v, 0.0)
            elif x >= hi:
                x, v = hi, min(v, 0.0)
        self.pos_mm, self.vel_mm_s = x * 1e3, v * 1e3
        return True
'''

SPRING_MAP = '''
# the spring's names -> the contract's signals
[inputs]
ValveY = "push"
[outputs]
Position = { var = "pos_mm", scale = 1e-3 }
Velocity = { var = "vel_mm_s", scale = 1e-3 }
'''


@pytest.fixture(scope="session")
def spring(run_cache):
    """(the spring FMU, its map)."""
    def build(d):
        from pythonfmu.builder import FmuBuilder
        src = os.path.join(d, "Spring.py")
        with open(src, "w") as f:
            f.write(SPRING_SCRIPT)
        fmu = str(FmuBuilder.build_FMU(src, dest=os.path.join(d, "spring.fmu")))
        with open(os.path.join(d, "spring.toml"), "w") as f:
            f.write(SPRING_MAP)
        return fmu, os.path.join(d, "spring.toml")
    return run_cache.get("fmi-spring", build)


# -- export ----------------------------------------------------------------------------------
def test_the_exported_fmu_passes_fmpys_checker_with_every_parameter_in_si(paper_fmu, hardware_fmu):
    for path, params in ((paper_fmu, CylinderParams()), (hardware_fmu, preset(HARDWARE))):
        assert validate_fmu(path) == []
        md = read_model_description(path)
        assert md.coSimulation is not None and md.coSimulation.canHandleVariableCommunicationStepSize
        by = {v.name: v for v in md.modelVariables}
        for name in PARAM_FIELDS:
            v = by[name]
            assert (v.causality, v.variability, v.initial) == ("parameter", "fixed", "exact"), name
            assert float(v.start) == pytest.approx(getattr(params, name), rel=1e-15, abs=0), name
            if name != "valve":
                assert v.unit, name
        assert [v.name for v in md.modelVariables if v.causality == "input"] == ["ValveY"]
        for name in ("x", "v", "p1", "p2", "T1", "T2", "p_supply", "T_supply", "end_retracted", "end_extended",
                     "air_supply", "air_vented"):
            assert by[name].causality == "output", name
        assert by["pm"].unit == "Pa" and by["L"].unit == "m" and by["tau_on"].unit == "s"


def test_without_its_initial_unknowns_the_fmu_fails_fmpys_checker(paper_fmu, tmp_path):
    """What a plain pythonfmu FMU lacks: pythonfmu writes ModelStructure/Outputs only, FMI gives an
    output initial="calculated" by default, and those must be InitialUnknowns."""
    bare = tmp_path / "bare.fmu"
    with zipfile.ZipFile(paper_fmu) as zin, zipfile.ZipFile(bare, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                start = text.index("<InitialUnknowns>")
                end = text.index("</InitialUnknowns>") + len("</InitialUnknowns>")
                data = (text[:start] + text[end:]).encode()
            zout.writestr(item, data)
    problems = validate_fmu(str(bare))
    assert any("InitialUnknowns does not contain the expected set of variables" in p for p in problems), problems


def test_the_port_valves_fmu_takes_the_port_solenoids_and_steps_as_the_node(run_cache):
    from dbc.valves import port_state
    from plant.node import PlantModel
    params = CylinderParams(valve=4, fx=2e-6, tau_on=5e-3, tau_off=8e-3)
    path = _export(run_cache, "fmi-ports", params)
    assert validate_fmu(path) == []
    md = read_model_description(path)
    assert [v.name for v in md.modelVariables if v.causality == "input"] == \
        ["ValveS1", "ValveE1", "ValveS2", "ValveE2", "ValveX"]
    native = PlantModel(params)
    with FmuPlant(path, params) as fmu:
        for state, scans in (("SE", 400), ("CE", 100), ("CCX", 50), ("ES", 200)):
            for _ in range(scans):
                for m in (native, fmu):
                    m.run_period(1e-3, [(0.0, (0, 0, port_state(state)))])
            assert fmu.y[X] == native.y[X] and fmu.y[V] == native.y[V], state
        assert fmu.impacts == native.impacts


def test_fmu_export_refuses_a_bad_output_and_step(tmp_path, capsys):
    assert main(["fmu", "export", "--out", str(tmp_path / "plant.zip")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["fmu", "export", "--out", str(tmp_path / "none" / "plant.fmu")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["fmu", "export", "--step", "0.5", "--out", str(tmp_path / "plant.fmu")]) == 2
    assert "--step" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "plant.fmu")


def _simulate_json(capsys, preset_name):
    assert main(["simulate", "--scan-period", "1", "--preset", preset_name, "--json"]) == 0
    return json.loads(capsys.readouterr().out)["strokes"][0]


def _fmpy_stroke(path, x1=0.355, x2=0.385):
    """The extend stroke driven through FMPy's co-simulation driver at a 1 ms communication step by
    the 4/2's sampled controller (the braking signal between x1 and x2), to the end switch."""
    md = read_model_description(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = fmpy.extract(path)
    fmu = instantiate_fmu(unzip, md, "CoSimulation")
    seen = {}

    def scan(t, recorder):
        x, = fmu.getReal([vr["x"]])
        if fmu.getBoolean([vr["end_extended"]])[0]:
            seen["v"], = fmu.getReal([vr["impact_velocity"]])
            seen["n"], = fmu.getInteger([vr["impact_count"]])
            return False
        fmu.setBoolean([vr["ValveY"]], [x1 <= x < x2])
        return True
    try:
        # the first scan's decision (the piston below x1: the extend signal) as the start value
        simulate_fmu(path, model_description=md, fmu_instance=fmu, start_values={"ValveY": False},
                     stop_time=4.0, output_interval=1e-3, step_finished=scan, output=["x"], terminate=True)
    finally:
        fmu.freeInstance()
        shutil.rmtree(unzip, ignore_errors=True)
    return seen


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", HARDWARE])
def test_a_stroke_through_fmpy_lands_as_simulate_says(name, paper_fmu, hardware_fmu, capsys):
    path = paper_fmu if name == "paper" else hardware_fmu
    got = _fmpy_stroke(path)
    want = _simulate_json(capsys, name)
    assert got["n"] == 1
    assert got["v"] == pytest.approx(want["final_velocity_m_s"], abs=1e-4)   # 0.1 mm/s


# -- import: the plant node -------------------------------------------------------------------
def _bench(bus_cfg, **kw):
    from tools.bench import Scenario, run_bench
    return run_bench(Scenario(bus=bus_cfg, timeout=90.0, **kw)).report


def _impacts(rep):
    return [(s["direction"], s["reached"], s["impact_velocity_m_s"], s["max_impact_m_s"]) for s in rep["strokes"]]


@pytest.mark.slow
def test_a_lockstep_bench_on_the_exported_fmu_equals_the_native_one(bus_cfg, hardware_fmu):
    params = user_values(HARDWARE)
    # without compensation this preset's dead times land above the 0.15 m/s limit: the limit is
    # lifted, the impacts are what is compared
    native = _bench(bus_cfg, params=params, max_impact=10.0)
    fmu = _bench(bus_cfg, params=params, fmu=hardware_fmu, max_impact=10.0)
    assert native["outcome"] == fmu["outcome"] == "completed", (native["explanation"], fmu["explanation"])
    for a, b in zip(_impacts(native), _impacts(fmu)):
        assert a[:2] == b[:2]
        assert b[2] == pytest.approx(a[2], abs=1e-4) and b[3] == pytest.approx(a[3], abs=1e-4)
    assert len(native["strokes"]) == len(fmu["strokes"]) == 2
    # the air bill is read from the recorded PlantAir frames: identical on a quiet machine
    # (32.642 NL both), 32.637 against 32.642 NL once at a load of 6 on 2 cores (a recorder that
    # misses a frame reads the next one)
    assert fmu["air"]["air_supply_nl"] == pytest.approx(native["air"]["air_supply_nl"], abs=0.05)


@pytest.mark.timing
@pytest.mark.slow
def test_a_realtime_bench_on_the_exported_fmu_lands_where_the_native_plant_would(bus_cfg, paper_fmu):
    """The baseline stroke in realtime (tests/test_bench.py's envelope: the sampled simulation
    with the valve 0..10 ms after its scan): the FMU stepped by the wall clock."""
    from conftest import realtime_envelope
    rep = _bench(bus_cfg, fmu=paper_fmu, clock="realtime", dwell=0.2, input_timeout=0.3, watchdog_time=0.05,
                 extend=(0.355, 0.385), retract=(0.045, 0.015), max_impact=10.0)
    assert rep["outcome"] == "completed", rep["explanation"]
    lo, hi = realtime_envelope()
    assert lo <= rep["strokes"][0]["impact_velocity_m_s"] <= hi


@pytest.mark.slow
def test_a_bench_on_an_independent_fmu_through_a_map_runs_and_reports(bus_cfg, spring):
    path, mapping = spring
    rep = _bench(bus_cfg, fmu=path, fmu_map=mapping, max_impact=10.0, dwell=0.1)
    assert rep["outcome"] == "completed", rep["explanation"]
    assert [s["direction"] for s in rep["strokes"]] == ["extend", "retract"]
    for s in rep["strokes"]:
        # the impacts the node found in the spring's kinematics: it hits its stops hard
        assert s["reached"] and s["impact_velocity_m_s"] > 0.5


@pytest.mark.slow
def test_an_fmu_that_fails_mid_run_ends_the_plant_and_the_bench_names_it(bus_cfg, spring, tmp_path):
    path, mapping = spring
    broken = tmp_path / "broken.toml"
    broken.write_text(open(mapping).read() + "[start]\nfail_at = 0.2\n")
    rep = _bench(bus_cfg, fmu=path, fmu_map=str(broken), max_impact=10.0)
    assert rep["outcome"] != "completed"
    assert "the plant node failed" in rep["explanation"] and "doStep" in rep["explanation"], rep["explanation"]
    assert "spring broke" in rep["explanation"]


def test_the_spring_steps_in_process_and_its_impacts_come_from_its_kinematics(spring, paper):
    path, mapping = spring
    with FmuPlant(path, paper, mapping) as m:
        assert m.end_switches() == (True, False)
        for _ in range(2000):
            m.run_period(1e-3, [(0.0, (0, 0, None))])      # the extend signal
            if m.end_switches()[1]:
                break
        assert m.y[X] == pytest.approx(0.39) and m.impacts == 1 and m.impact_stop == 2
        assert m.impact_velocity > 0.5 and m.impact_log[0][1] == 2


def test_an_fmu_whose_step_fails_raises_naming_the_call_and_the_time(spring, paper, paper_fmu, tmp_path):
    import gc
    path, mapping = spring
    broken = tmp_path / "broken.toml"
    broken.write_text(open(mapping).read() + "[start]\nfail_at = 0.005\n")
    for _ in range(3):
        with FmuPlant(path, paper, str(broken)) as m:
            m.run_period(1e-3, [(0.0, (0, 0, None))])
            with pytest.raises(FmuError, match=r"doStep from t = 0\.00[34]\d+ s by 1 ms failed.*spring broke"):
                for _ in range(10):
                    m.run_period(1e-3, [(0.0, (0, 0, None))])
            assert m._fatal      # fmi2Fatal: never called again, not even freed
    # after a fatal status pythonfmu's freeInstance would release its objects a second time: this
    # process went on to crash in a later garbage collection; it does not
    for p, mp in ((path, mapping), (paper_fmu, None)):
        with FmuPlant(p, paper, mp) as m:
            m.run_period(1e-3, [(0.0, (0, 0, None))])
    gc.collect()


# -- model exchange: a C FMU compiled here ----------------------------------------------------
ME_C = r'''
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"
/* a mass on a spring with a damper, pushed by +-F as the input u says; states x, v [m, m/s] */
typedef struct { double t, x, v, m, k, c, F, xr; int u; } M;
const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean l, size_t n, const fmi2String x[]) { return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String n, fmi2Type t, fmi2String g, fmi2String r,
                              const fmi2CallbackFunctions* f, fmi2Boolean v, fmi2Boolean l) {
    M* s = calloc(1, sizeof(M));
    s->x = 0.01; s->m = 20; s->k = 300; s->c = 150; s->F = 600; s->xr = 0.2; s->u = 1;
    return s;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real d, fmi2Boolean e, fmi2Real f) { return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { return fmi2Error; }
static double der_v(M* s) { return ((s->u ? -s->F : s->F) - s->k * (s->x - s->xr) - s->c * s->v) / s->m; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    M* s = c;
    for (size_t i = 0; i < n; i++) switch (vr[i]) {
        case 0: v[i] = s->x; break; case 1: v[i] = s->v; break;
        case 2: v[i] = s->v; break; case 3: v[i] = der_v(s); break;
        case 4: v[i] = s->k; break; default: return fmi2Error; }
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    M* s = c;
    for (size_t i = 0; i < n; i++) { if (vr[i] == 4) s->k = v[i]; else return fmi2Error; }
    return fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    for (size_t i = 0; i < n; i++) { if (vr[i] == 0) v[i] = ((M*)c)->u; else return fmi2Error; }
    return fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    for (size_t i = 0; i < n; i++) { if (vr[i] == 0) ((M*)c)->u = v[i] != 0; else return fmi2Error; }
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) { return n ? fmi2Error : fmi2OK; }
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate* s) { return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate* s) { return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t* n) { return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate* s) { return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na,
    const fmi2ValueReference b[], size_t nb, const fmi2Real d[], fmi2Real e[]) { return fmi2Error; }
fmi2Status fmi2EnterEventMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo* e) {
    memset(e, 0, sizeof(*e)); return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean a, fmi2Boolean* e, fmi2Boolean* t) {
    *e = fmi2False; *t = fmi2False; return fmi2OK;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((M*)c)->t = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) {
    ((M*)c)->x = x[0]; ((M*)c)->v = x[1]; return fmi2OK;
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real d[], size_t n) {
    d[0] = ((M*)c)->v; d[1] = der_v(c); return fmi2OK;
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) { return fmi2OK; }
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    x[0] = ((M*)c)->x; x[1] = ((M*)c)->v; return fmi2OK;
}
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    x[0] = 1; x[1] = 1; return fmi2OK;
}
'''

ME_XML = '''<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="springme" guid="{6d5b4e8a-0c1f-4d7e-9a3b-2f1e0d9c8b7a}"
    numberOfEventIndicators="0">
  <ModelExchange modelIdentifier="springme" canNotUseMemoryManagementFunctions="true"/>
  <ModelVariables>
    <ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="exact">
      <Real start="0.01"/></ScalarVariable>
    <ScalarVariable name="der(x)" valueReference="2" causality="local" variability="continuous">
      <Real derivative="1"/></ScalarVariable>
    <ScalarVariable name="v" valueReference="1" causality="output" variability="continuous" initial="exact">
      <Real start="0"/></ScalarVariable>
    <ScalarVariable name="der(v)" valueReference="3" causality="local" variability="continuous">
      <Real derivative="3"/></ScalarVariable>
    <ScalarVariable name="u" valueReference="0" causality="input" variability="discrete">
      <Boolean start="true"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="4" causality="parameter" variability="fixed" initial="exact">
      <Real start="300"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="1"/><Unknown index="3"/></Outputs>
    <Derivatives><Unknown index="2"/><Unknown index="4"/></Derivatives>
    <InitialUnknowns><Unknown index="2"/><Unknown index="4"/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
'''

ME_MAP = '''
[inputs]
ValveY = "u"
[outputs]
Position = "x"
Velocity = "v"
[start]
k = 250.0
[fmu]
kind = "model-exchange"
max_step = 1e-3
'''


@pytest.fixture(scope="session")
def me_fmu(run_cache):
    """(a model-exchange FMU compiled from C here, its map); skipped without a C compiler."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler on this machine: the model-exchange FMU cannot be built")

    def build(d):
        from fmpy import platform, sharedLibraryExtension
        src = os.path.join(d, "springme.c")
        with open(src, "w") as f:
            f.write(ME_C)
        lib = os.path.join(d, "springme" + sharedLibraryExtension)
        inc = os.path.join(os.path.dirname(fmpy.__file__), "c-code")
        subprocess.run([cc, "-shared", "-fPIC", "-O1", "-I", inc, "-o", lib, src], check=True, timeout=120)
        fmu = os.path.join(d, "springme.fmu")
        with zipfile.ZipFile(fmu, "w") as z:
            z.writestr("modelDescription.xml", ME_XML)
            z.write(lib, f"binaries/{platform}/springme{sharedLibraryExtension}")
        with open(os.path.join(d, "springme.toml"), "w") as f:
            f.write(ME_MAP)
        return fmu, os.path.join(d, "springme.toml")
    return run_cache.get("fmi-me", build)


def test_a_model_exchange_fmu_runs_through_fmpys_solver_as_the_ode_says(me_fmu, paper):
    from scipy.integrate import solve_ivp
    path, mapping = me_fmu
    assert validate_fmu(path) == []
    u_of = [1, 0, 0, 1, 1, 0]                     # the solenoid, 50 ms each: pushed back, then on
    k, m, c, F, xr = 250.0, 20.0, 150.0, 600.0, 0.2   # k as the map's [start] set it

    def rhs(t, s, u):
        return [s[1], ((-F if u else F) - k * (s[0] - xr) - c * s[1]) / m]
    s = [0.01, 0.0]
    with FmuPlant(path, paper, mapping) as plant:
        assert plant.kind == "model-exchange"
        for u in u_of:
            for _ in range(50):
                plant.run_period(1e-3, [(0.0, (u, 0, None))])
            s = solve_ivp(rhs, (0, 0.05), s, args=(u,), rtol=1e-11, atol=1e-13).y[:, -1]
            assert plant.y[X] == pytest.approx(s[0], abs=2e-6) and plant.y[V] == pytest.approx(s[1], abs=2e-5)
        assert plant.t == pytest.approx(0.3)
        assert plant.y[X] > 0.02      # it moved (the inputs reached the model)


# -- bad input --------------------------------------------------------------------------------
def _refused(capsys, argv):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: "), err
    return err


def _rezip(src, dst, drop=(), replace_with=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if any(item.filename.startswith(d) for d in drop):
                continue
            data = zin.read(item)
            if replace_with and item.filename in replace_with:
                data = replace_with[item.filename]
            zout.writestr(item, data)
    return str(dst)


def test_bad_fmus_are_refused_naming_the_cause(tmp_path, capsys, paper_fmu, spring):
    not_zip = tmp_path / "text.fmu"
    not_zip.write_text("not an archive")
    assert "not an FMU (not a zip archive)" in _refused(capsys, ["plant", "--fmu", str(not_zip)])
    empty = _rezip(paper_fmu, tmp_path / "nomd.fmu", drop=("modelDescription.xml",))
    assert "no modelDescription.xml" in _refused(capsys, ["plant", "--fmu", empty])
    bad = _rezip(paper_fmu, tmp_path / "badmd.fmu",
                 replace_with={"modelDescription.xml": b"<fmiModelDescription fmiVersion='2.0'"})
    assert "modelDescription.xml is malformed" in _refused(capsys, ["plant", "--fmu", bad])
    nobin = _rezip(paper_fmu, tmp_path / "win.fmu", drop=("binaries/linux64",))
    assert re.search(r"no binary for this machine \(binaries/linux64/PneumohilPlant_[0-9a-f]{10}\.so; it has win64\)",
                     _refused(capsys, ["bench", "--fmu", nobin]))
    assert "no such file" in _refused(capsys, ["bench", "--fmu", str(tmp_path / "none.fmu")])
    path, mapping = spring
    # the spring without its map: the export's names are not its names
    assert "has no variable 'ValveY' for the solenoid ValveY" in _refused(capsys, ["plant", "--fmu", path])
    nopos = tmp_path / "nopos.toml"
    nopos.write_text('[inputs]\nValveY = "push"\n[outputs]\nVelocity = "vel_mm_s"\n')
    assert "Position is required and not mapped" in _refused(capsys, ["bench", "--fmu", path, "--map", str(nopos)])
    typo = tmp_path / "typo.toml"
    typo.write_text(SPRING_MAP.replace('"pos_mm"', '"pos_m"'))
    assert "has no variable 'pos_m' for Position" in _refused(capsys, ["plant", "--fmu", path, "--map", str(typo)])
    assert "--map is for --fmu" in _refused(capsys, ["plant", "--map", str(typo)])
    wrong = tmp_path / "wrong.toml"
    wrong.write_text('[outputs]\nPosition = "x"\nSpeed = "v"\n')
    assert "Speed is not a plant signal" in _refused(capsys, ["plant", "--fmu", paper_fmu, "--map", str(wrong)])
    me = tmp_path / "me.toml"
    me.write_text('[fmu]\nkind = "model-exchange"\n')
    assert "has no model-exchange interface (it offers co-simulation)" in \
        _refused(capsys, ["plant", "--fmu", paper_fmu, "--map", str(me)])
    # a 2/2 cylinder needs the port solenoids, which the 4/2's FMU has not
    assert "the solenoid ValveS1" in _refused(capsys, ["plant", "--fmu", paper_fmu, "--param", "valve=2/2"])


def test_fmu_check_reports_the_validation_and_the_map(capsys, paper_fmu, spring):
    assert main(["fmu", "check", paper_fmu]) == 0
    out = capsys.readouterr().out
    assert "validation (FMPy): passed" in out and "Position        <- x" in out
    path, mapping = spring
    lines = check_fmu(path, CylinderParams(), mapping)
    text = "\n".join(lines)
    # a plain pythonfmu FMU: the checker's finding, and what the node does in its place
    assert "InitialUnknowns does not contain the expected set of variables" in text
    assert "Position        <- pos_mm * 0.001" in text and "impacts: found by the node" in text


def test_an_fmu_parameter_set_through_the_map_reaches_the_model(spring, paper, tmp_path):
    path, mapping = spring
    slow = tmp_path / "slow.toml"
    slow.write_text(open(mapping).read() + "[start]\nforce = 300.0\n")
    ends = []
    for mp in (mapping, str(slow)):
        with FmuPlant(path, paper, mp) as m:
            for _ in range(100):
                m.run_period(1e-3, [(0.0, (0, 0, None))])
            ends.append(m.y[X])
    assert ends[1] < ends[0]
    with pytest.raises(ParameterError, match="no variable 'nothing'"):
        bad = tmp_path / "bad.toml"
        bad.write_text(open(mapping).read() + "[start]\nnothing = 1.0\n")
        load_fmu(path, paper, str(bad))


def test_fmus_instantiated_again_and_again_in_one_process_stay_whole(paper_fmu, hardware_fmu, spring, paper):
    """pythonfmu 0.7 releases a script module's dict once too often per instantiation (without
    the reference given back the third instance found its module emptied, or the interpreter
    crashed later): ours and a foreign pythonfmu FMU, each many times."""
    import gc
    path, mapping = spring
    for _ in range(8):
        for p, mp, cyl in ((paper_fmu, None, paper), (hardware_fmu, None, preset(HARDWARE)), (path, mapping, paper)):
            with FmuPlant(p, cyl, mp) as m:
                m.run_period(1e-3, [(0.0, (0, 0, None))])
                assert m.t == pytest.approx(1e-3)
        gc.collect()
    assert _fmpy_stroke(paper_fmu)["n"] == 1


@pytest.mark.slow
def test_a_process_that_ran_pythonfmu_fmus_exits_cleanly(paper_fmu, spring, tmp_path):
    """pythonfmu's Linux wrapper releases its static PyState twice at the process's exit (a use
    after free that aborted about one process in twenty that ran its FMUs): the plant node
    empties it when it closes an FMU.  Processes that open, run, fail and close ours and the
    spring exit with status 0."""
    import sys
    path, mapping = spring
    broken = tmp_path / "broken.toml"
    broken.write_text(open(mapping).read() + "[start]\nfail_at = 0.003\n")
    script = tmp_path / "run.py"
    script.write_text(f"""
from plant import CylinderParams
from plant.fmu import FmuError, FmuPlant
p = CylinderParams()
for fmu, mp in [({paper_fmu!r}, None), ({path!r}, {mapping!r}), ({path!r}, {str(broken)!r})] * 3:
    try:
        with FmuPlant(fmu, p, mp) as m:
            for _ in range(5):
                m.run_period(1e-3, [(0.0, (0, 0, None))])
    except FmuError:
        pass
print("ran")
""")
    for _ in range(6):
        r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
        assert (r.returncode, r.stdout.strip()) == (0, "ran"), r.stderr[-500:]


# -- after the review ---------------------------------------------------------------------------
def test_an_exported_fmu_is_refused_beside_another_cylinder(paper_fmu, hardware_fmu, tmp_path):
    """The exported FMU declares its cylinder: run beside the cylinder it was exported for it
    loads; beside another (the review: a 5/2 preset's FMU on a 4/2 bench never moved) it is
    refused by name, unless the map sets the FMU's values to the cylinder's."""
    load_fmu(paper_fmu, CylinderParams())
    load_fmu(hardware_fmu, preset(HARDWARE))
    with pytest.raises(ParameterError, match=r"exported for another cylinder: .*m 350 \(the cylinder's 123\)"):
        load_fmu(paper_fmu, CylinderParams(m=123.0))
    with pytest.raises(ParameterError, match="exported for another cylinder"):
        load_fmu(hardware_fmu, CylinderParams())
    from plant.fmu_map import DEFAULT_MAP
    m = tmp_path / "m.toml"
    m.write_text(_map_with_start(DEFAULT_MAP, {"m": 123.0}))
    load_fmu(paper_fmu, CylinderParams(m=123.0), str(m))


def _map_with_start(default_map, start: dict) -> str:
    """The default map written out as TOML, with a [start] table."""
    lines = []
    lines += ["[inputs]", 'ValveY = "ValveY"']                    # (the 4/2's one solenoid)
    lines += ["[outputs]"] + [f'{k} = "{v}"' for k, v in default_map["outputs"].items()]
    lines += ["[start]"] + [f"{k} = {v!r}" for k, v in start.items()]
    return "\n".join(lines) + "\n"


def test_a_string_variable_cannot_carry_a_signal(spring, paper):
    """A String variable mapped as the position is refused before the run (the review: it
    failed at instantiation with a bare KeyError)."""
    from plant.fmu_map import _check_type, load_map
    fmap = load_map(spring[1])

    class Var:
        name, type = "label", "String"
    with pytest.raises(ParameterError, match="'label' for Position is a String variable"):
        _check_type(spring[0], Var, "Position", fmap)


def test_an_fmu_call_that_never_returns_ends_the_node_naming_it():
    """A doStep that hangs (the review: the node ignored SIGINT and SIGTERM until SIGKILL) ends
    the process after the call timeout with exit status 3 and the call named."""
    import sys
    import textwrap
    import time
    code = textwrap.dedent("""
        import time
        import plant.fmu as F
        F.CALL_TIMEOUT = 0.3
        p = F.FmuPlant.__new__(F.FmuPlant)
        p.path = "hang.fmu"
        with p._calling("doStep from t = 0.199000 s by 1 ms"):
            time.sleep(30)
    """)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, (r.returncode, r.stderr)
    assert "error: FMU hang.fmu: doStep from t = 0.199000 s by 1 ms did not return within 0.3 s" in r.stderr
    assert time.monotonic() - t0 < 20


def test_an_fmu_output_that_is_not_finite_is_an_fmu_error():
    """NaN from the FMU is its failure, named with the variable and the time (the review: it
    became a contract error, exit status 2)."""
    import plant.fmu as F
    p = F.FmuPlant.__new__(F.FmuPlant)
    p.path, p.t, p.params = "nan.fmu", 0.25, CylinderParams()
    p.y = np.zeros(NSTATE)

    class E:
        name, scale, offset = "x", 1.0, 0.0
    p._readers = [(lambda vrs: [float("nan")], [0], [("Position", E)])]
    with pytest.raises(FmuError, match=r"its output 'x' \(Position\) is nan at t = 0.250000 s"):
        p._read()


def test_an_fmu_without_its_resources_or_with_an_empty_binary_is_refused(paper_fmu, tmp_path, capsys):
    """The review: without resources/ a pythonfmu FMU segfaulted the plant node, an empty binary
    passed fmu check; both are refused by name before anything runs."""
    from fmpy import platform, read_model_description, sharedLibraryExtension
    ident = read_model_description(paper_fmu).coSimulation.modelIdentifier
    nores = tmp_path / "nores.fmu"
    _rezip(paper_fmu, nores, drop=("resources/",))
    assert main(["fmu", "check", str(nores)]) == 2
    assert "a pythonfmu FMU without its script (resources/slavemodule.txt is missing)" in capsys.readouterr().err
    empty = tmp_path / "empty.fmu"
    _rezip(paper_fmu, empty, replace_with={f"binaries/{platform}/{ident}{sharedLibraryExtension}": b""})
    assert main(["fmu", "check", str(empty)]) == 2
    assert "is no shared library (empty)" in capsys.readouterr().err
