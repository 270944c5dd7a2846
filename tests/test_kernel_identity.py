"""The kernels' bits, pinned: a SHA-256 over a batch that runs every driver and every effect.

A refactoring of the compiled kernels (plant/_kernels.py, plant/_adaptive.py and the modules
they were split into) must not change a single bit of any result.  This test runs, through the
public face (plant.simulate_*), a batch covering

- the event mode with RK4 (the shared acceleration prefix and the branches of many braking
  starts, one cylinder; and distinct cylinders), the timed-valve driver (valve dead times), the
  adaptive dopri5 driver (with turn_back, impacts_only and per-stroke options);
- the sampled controller (plain and compensating, with a position resolution) for strokes and
  for cycles with a dwell;
- holds after the arrival and the latch;
- every effect of the plant: the paper's model, the four valve types, ISO 6358 ratings, valve
  dead times, seal friction with stiction, wall heat, end-position cushions, a stroke that stalls
  and turns back;

and compares the SHA-256 of each part's result arrays with the digest the code had before the
refactoring.  A part's digest that changes names the driver that changed.

The digests hold for this machine's arithmetic (x86-64, numba's LLVM without fast-math): a CPU
or a numba whose libm rounds differently would change them without a code change; the rest of
the suite checks the figures against references with tolerances.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from plant import CylinderParams, SampledController, Solver, StrokeOptions, simulate_cycle, simulate_strokes
from plant.layout import M_VSWITCH
from plant.presets import preset

pytestmark = pytest.mark.slow

#: part -> SHA-256 of its result arrays, measured on the code before the kernels were split (the
#: adaptive parts: since dopri5's largest step went from 10 to 50 ms and its step stopped growing
#: right after a rejection, then since a stroke holds a chamber at its reservoir's balance,
#: plant._adaptive.stroke_held, and since its flow reversals are located to the pressure's
#: roundoff, plant.integrate.make_level_locator's at_roundoff, since the stroke holds a
#: chamber only before its braking starts and books the air a held chamber's setting takes, and
#: since dopri5 is first same as last: a step's end is its last stage's state, where the sum of
#: the stages rounds otherwise than the weights' own sum did; the final velocities of
#: bench_simulate.py --near-cliff's sample the same to 2 digits against solve_ivp)
DIGESTS = {
    'adaptive-plants': 'ff802b5454ffeaea1fff1e2c3f70391e87aa2bbe8538e1bbc4ae2759199efb1f',
    'adaptive-plants-retract': '6df31d8d845cf8052badb0ec629d8e2270a24102d2d0150ae148181b7602694f',
    'adaptive-shared': 'bfe5c926b113de277835c7e43a8191059626acaad175853fbdd9ed093f494e0e',
    'cycle-comp-5/3-closed': 'e617ba983a46f9b175b0c6c11865987cebf8f08f33ea5958bd5442d080cd0b75',
    'cycle-comp-cushioned': '55103e8c8b23876fab745e6d3a47f8c5a86a19d95ce2b00510f7030072cbf6a6',
    'cycle-comp-paper': '87216ca91136c8d97cda09dc58e57799c1145b1b706a786a70795a15e698111d',
    'cycle-comp-real': '7e53b86ff8a6747bbb0f2dadde31b9ee093d287e027516f7cff6d67f004e479a',
    'cycle-dopri5': '4f7fabb356baf90b75028daf13c483118037e8aac0c455e16d94d1b36d05aa08',
    'cycle-event-5/3-closed': '267362ee5f47c79e82b7f1b81f1c6ba89827b768bdfd32a77b8e8213acedd258',
    'cycle-event-cushioned': '45e2b84e3a45998fd9fb8aef913cb2e55aa3f4dc46275c8cc7f9b5885bdb9876',
    'cycle-event-paper': '950a73815f08d9605c64c94fcbc692b2ab4fe791ca786b4290f97d73f63fb427',
    'cycle-event-real': '35454d0f9a8e2ecf14a76d294cb6771076924cb2bda76a646ba3a9a33841c860',
    'cycle-sampled-5/3-closed': '1ddc2f72b107bdb1fd1b078d4bb98beded7e2bd07af42b1adf0b84df4d9e91f8',
    'cycle-sampled-cushioned': 'f578ae34338b3ab3ffe4ed6559f1aa2200c0233e487a1bb65d950aa2a961fdf9',
    'cycle-sampled-paper': 'c02081213a762ec714016e4251aaa2d1139302337fe406cb3f98ea59eb6773e9',
    'cycle-sampled-real': 'c13b3c94b5473fc3704560d222d687d1cc7991f6ab9e97baa023a403d6c71853',
    'event-rk4-plants': 'b6d3b7efa94fc936693d2703fb108f342614a12a8fc5991e36f656900b00f968',
    'event-rk4-plants-retract': 'ec2f4a7647483c86d80c8e86c60a19362f82710fddba19c30effac51e1ca14c4',
    'event-rk4-retract': '75b25645415147f59b1828ba830865cd0fbec1503c43a577c3156283745ff391',
    'event-rk4-shared': '7525216c599472a3ed30f2a6315d78520afcaa9aff07ff2a74dcb03ef75ad00b',
    'sampled-strokes': '2361dea8dba67a49a501f22161f7723eec56db61fd2f0d6c13bb25c0f43f5b7d',
    'sampled-strokes-comp': '23b8b9488f82773e8ceca938e54441989f82b321b7788bdc1631078ef20683e4',
}


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _batch(b) -> str:
    # the metrics' columns up to M_TWINDOW, the row the digests were taken of (M_VSWITCH, the speed
    # at a switching after the braking start, came later: tests/test_layout.py checks it)
    return _digest(b.metrics[:, :M_VSWITCH], b.y0, b.y_end)


def _cycle(c) -> str:
    parts = [s.metrics if hasattr(s, "metrics") else np.array([s.final_velocity, s.rebound, s.stroke_time,
                                                               s.impacts, s.max_impact, s.travel_back])
             for s in c.strokes]
    tr = c.trajectory
    rec = [] if tr is None else [tr.t, tr.y]
    return _digest(*parts, *rec, np.asarray(c.stroke_offsets))


def _plants():
    base = CylinderParams()
    return {
        "paper": base,
        "real": preset("paper-real"),
        "cushioned": preset("paper-cushioned"),
        "5/2": preset("iso15552-100-real"),
        "5/3-closed": preset("iso15552-100-5/3"),
        "5/3-exhaust": CylinderParams(valve=3, C1=2e-8, C2=2e-8, tau_on=0.01, tau_off=0.015),
        "light-short": CylinderParams(L=0.3, m=200.0, pm=0.45e6),
    }


def _parts():
    P = _plants()
    x1s = np.linspace(0.330, 0.372, 15)          # past the cliff (turns back) to early braking
    r1s = 0.41 - x1s
    sc = SampledController(period=1e-3, delay=0.2e-3, position_resolution=1e-5)
    comp = SampledController(period=1e-3, delay=0.2e-3, position_resolution=1e-5, compensate=True)
    comp_told = SampledController(period=1e-3, delay=0.2e-3, position_resolution=1e-5, compensate=True,
                                  tau_on=0.01, tau_off=0.012)
    parts = {}
    # event mode, RK4: one cylinder, many braking starts (prefix + branches), both directions
    parts["event-rk4-shared"] = lambda: _batch(simulate_strokes(P["paper"], x1s, 0.385, "extend",
                                                                solver=Solver(h=1e-4),
                                                                options=StrokeOptions(hold=0.3, latch=1.2e-3)))
    parts["event-rk4-retract"] = lambda: _batch(simulate_strokes(P["paper"], r1s, 0.025, "retract",
                                                                 solver=Solver(h=2e-4),
                                                                 options=StrokeOptions(hold=0.2)))
    # event mode, RK4: distinct cylinders with every effect (timed valves among them)
    plist = list(P.values())
    ext1 = np.array([p.x_end - 0.04 for p in plist])
    ext2 = np.array([p.x_end - 0.01 for p in plist])
    ret1 = np.array([p.x_start + 0.04 for p in plist])
    ret2 = np.array([p.x_start + 0.005 for p in plist])
    parts["event-rk4-plants"] = lambda: _batch(simulate_strokes(plist, ext1, ext2, "extend", solver=Solver(h=1e-4),
                                                                options=StrokeOptions(hold=0.3)))
    parts["event-rk4-plants-retract"] = lambda: _batch(simulate_strokes(plist, ret1, ret2, "retract",
                                                                        solver=Solver(h=1e-4),
                                                                        options=StrokeOptions(hold=0.3, latch=1e-3)))
    # adaptive dopri5: shared groups, per-stroke options, turn_back, impacts_only
    n = x1s.size
    per = StrokeOptions(hold=np.where(np.arange(n) % 2, 0.3, 0.0), latch=1.2e-3,
                        turn_back=np.where(np.arange(n) % 3 == 0, 0.02, 0.0), impacts_only=np.arange(n) % 4 == 1)
    parts["adaptive-shared"] = lambda: _batch(simulate_strokes(P["paper"], x1s, 0.385, "extend",
                                                               solver=Solver("dopri5", rtol=1e-8), options=per))
    parts["adaptive-plants"] = lambda: _batch(simulate_strokes(plist, ext1, ext2, "extend",
                                                               solver=Solver("dopri5", rtol=1e-7),
                                                               options=StrokeOptions(hold=0.3)))
    parts["adaptive-plants-retract"] = lambda: _batch(simulate_strokes(plist, ret1, ret2, "retract",
                                                                       solver=Solver("dopri5", rtol=1e-6),
                                                                       options=StrokeOptions(hold=0.2, turn_back=0.01,
                                                                                             impacts_only=True)))
    # sampled controller, strokes: plain and compensating
    parts["sampled-strokes"] = lambda: _batch(simulate_strokes(plist, ext1, ext2, "extend", solver=Solver(h=1e-4),
                                                               options=StrokeOptions(hold=0.3), controller=sc))
    parts["sampled-strokes-comp"] = lambda: _batch(simulate_strokes(plist, ret1, ret2, "retract",
                                                                    solver=Solver(h=1e-4),
                                                                    options=StrokeOptions(hold=0.3),
                                                                    controller=comp_told))
    # cycles with a dwell: the sampled controller's whole-cycle program, and the event mode
    for name in ("paper", "real", "cushioned", "5/3-closed"):
        parts[f"cycle-sampled-{name}"] = (lambda p=P[name]: _cycle(simulate_cycle(p, (0.35, 0.385), (0.06, 0.015),
                                                                                  cycles=2, dwell=0.2, settle=0.2,
                                                                                  solver=Solver(h=1e-4),
                                                                                  controller=sc)))
        parts[f"cycle-comp-{name}"] = (lambda p=P[name]: _cycle(simulate_cycle(p, (0.35, 0.385), (0.06, 0.015),
                                                                               cycles=1, dwell=0.2, settle=0.2,
                                                                               solver=Solver(h=1e-4),
                                                                               controller=comp, record=False)))
        parts[f"cycle-event-{name}"] = (lambda p=P[name]: _cycle(simulate_cycle(p, (0.35, 0.385), (0.06, 0.015),
                                                                                cycles=1, dwell=0.2, settle=0.2,
                                                                                solver=Solver(h=1e-4))))
    parts["cycle-dopri5"] = lambda: _cycle(simulate_cycle(P["real"], (0.35, 0.385), (0.06, 0.015), cycles=1,
                                                          dwell=0.2, settle=0.2, solver=Solver("dopri5"),
                                                          record=False))
    return parts


PARTS = _parts()


@pytest.mark.parametrize("part", sorted(PARTS))
def test_the_kernels_bits_are_those_before_the_split(part):
    got = PARTS[part]()
    assert got == DIGESTS[part], f"{part}: the kernels' results changed (sha256 {got})"


if __name__ == "__main__":          # print the digests of today's code, for DIGESTS
    for name in sorted(PARTS):
        print(f"    {name!r}: {PARTS[name]()!r},")
