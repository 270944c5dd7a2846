"""The lockstep bench under a flood of junk and malformed datagrams, at several rates side by side.

Run:  python benchmarks/bench_flood.py [--rates 2000,5000,10000] [--stroke 200]

One clean lockstep cycle, then the same cycle with ``tests/forge.py`` flooding the bench's own
private host bus (interface-local group, hop limit 0; bounded in count and time) at each rate.
For each it prints the outcome, whether the impacts are the clean run's, the wall time, the rate
the flooder really sent, the junk the recorder and each node counted (received / offered: what
the node could take off its socket; the kernel drops the rest), and the machine floor beside it.

Every node reads the whole bus, so a flood costs each of them (plant, controller, the bench's
recorder) its Python receive path per datagram, and the flooder a core of its own: on a 2-core
machine the rate they keep up with is a property of the machine's speed.  Beyond it the sockets
overflow and the queues add tens of milliseconds a hop; lockstep then crawls (every scan a round
trip through both queues) and the controller gives up on a scan after 2 s (INPUT_TIMEOUT): the
run says so and goes to FAULT, the valve de-energised; it never reports different impacts.  The
test suite floods at a rate a loaded 2-core machine keeps up with
(tests/test_adversary.py); the 10 kHz case of the hardening issue is this benchmark's.

Exit status 1 if a run that completed has other impacts than the clean run (the data path is
wrong), 0 otherwise (a FAULT under a flood the machine cannot carry is reported, not a failure).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

import dbc  # noqa: E402
from dbc.options import arg_number  # noqa: E402
from tools.bench import Scenario, run_bench  # noqa: E402

from _floor import rk4_step_us  # noqa: E402

sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from forge import run_flooded  # noqa: E402


def impacts(rep):
    """The commanded strokes' impacts at the wire's resolution (0.1 mm/s)."""
    return [round(s["impact_velocity_m_s"], 4) for s in rep["strokes"] if s["commanded"]]


def _rates(text: str) -> list[float]:
    try:
        rates = [float(r) for r in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if not all(100 <= r <= 20000 for r in rates):      # NaN is never in range
        raise argparse.ArgumentTypeError(f"each rate must be within 100..20000 datagrams/s, got {text!r}")
    return rates


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rates", type=_rates, default="2000,5000,10000",
                    help="datagrams/s, a comma list, each 100..20000")
    ap.add_argument("--stroke", type=arg_number(10.0, 2000.0, "mm"), default=200.0, help="the cylinder's stroke [mm]")
    args = ap.parse_args(argv)
    rates = args.rates
    floor0 = rk4_step_us()
    sc = Scenario(bus=dbc.private_bus_config(), cycles=1, dwell=0.2, timeout=120.0,
                  params={"L": args.stroke})
    t0 = time.monotonic()
    clean = run_bench(sc).report
    t_clean = time.monotonic() - t0
    print(f"machine floor: {floor0:.2f} us per RK4 step (0.35-0.4 on a good minute)")
    print(f"clean lockstep cycle, {args.stroke:g} mm stroke: {clean['outcome']}, impacts {impacts(clean)}, "
          f"{t_clean:.1f} s")
    print(f"{'rate /s':>8} {'sent /s':>8} {'outcome':<18} {'same':>5} {'wall s':>7} {'recorder':>9} "
          f"{'plant':>7} {'ctrl':>7}  (malformed + unknown counted, per s of the run)")
    bad = 0
    for rate in rates:
        rep, took, sent = run_flooded(sc, rate)
        w = rep["wire"]
        junk = w["malformed_datagrams"] + w["unknown"] + w["malformed"]
        node = {n: sum(rep["nodes"][n]["network"]["received"].get(k, 0) for k in ("malformed", "unknown"))
                for n in ("plant", "controller")}
        same = impacts(rep) == impacts(clean)
        if rep["outcome"] == "completed" and not same:
            bad += 1
        print(f"{rate:8.0f} {sent:8.0f} {rep['outcome']:<18} {'yes' if same else 'no':>5} {took:7.1f} "
              f"{junk / took:9.0f} {node['plant'] / took:7.0f} {node['controller'] / took:7.0f}")
    print(f"machine floor after: {rk4_step_us():.2f} us per RK4 step")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
