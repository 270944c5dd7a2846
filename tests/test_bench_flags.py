"""The bench's one table from scenario fields to node options (tools.bench.NODE_FLAGS): what it
gives each node, read back through that node's own parser, is the scenario in the node's units."""
from __future__ import annotations

import pytest

import dbc
from dbc.nodecli import Parser
from tools.bench import NODE_FLAGS, Scenario, node_args


def _parsed(node: str, sc: Scenario):
    if node == "plant":
        from plant.node import add_arguments
    else:
        from firmware_sim.node import add_arguments
    p = Parser(prog=node)
    add_arguments(p)
    return p.parse_args(node_args(sc, node) + ["--stats", "s.json"])


def test_every_row_is_an_option_its_nodes_take():
    sc = Scenario(clock="realtime", busy_wait=True, watchdog_time=0.05, extend=(0.355, 0.385),
                  retract=(0.045, 0.015), learn=True, learned_dir="d", flash_dir="f", params={"m": 20.0})
    for node in ("plant", "controller"):
        _parsed(node, sc)        # an unknown option or a value it refuses: SystemExit
    assert {n for row in NODE_FLAGS for n in row.nodes} == {"plant", "controller"}


def test_the_controller_gets_the_scenario_in_its_units():
    sc = Scenario(clock="realtime", period=2e-3, dwell=0.1, input_timeout=0.03, watchdog_time=0.05,
                  extend=(0.355, 0.385), retract=(0.045, 0.015), compensate=True, poll_spin=1e-5,
                  params={"L": 350.0, "x01": 12.0, "tau_on": 5.0, "tau_off": 7.5, "valve": "5/2"})
    a = _parsed("controller", sc)
    assert (a.clock, a.period, a.dwell, a.input_timeout, a.watchdog_time) == ("realtime", 2.0, 100.0, 30.0, 50.0)
    assert (a.extend, a.retract) == ("355.000000,385.000000", "45.000000,15.000000")
    assert (a.stroke, a.x01, a.valve) == (350.0, 12.0, "5/2")
    assert a.compensate and not a.learn and a.flash is None
    # the latency is the scenario's, in seconds on the Python side, in ms on the node's
    assert a.latency == pytest.approx(sc.latency * 1e3) and sc.latency == 0.2e-3
    assert (a.tau_on, a.tau_off) == (5.0, 7.5)
    assert a.poll_spin == 10.0 and a.duration == sc.timeout + 10


def test_a_flashed_controller_is_told_its_cylinder_not_coordinates(tmp_path):
    sc = Scenario(flash_dir=str(tmp_path), learn=True, max_impact=0.2, params={"m": 250.0, "pm": 0.6})
    args = node_args(sc, "controller")
    assert "--extend" not in args and "--retract" not in args
    a = _parsed("controller", sc)
    assert (a.flash, a.mass, a.pressure, a.max_impact) == (str(tmp_path), 250.0, 0.6, 0.2)
    assert a.learn and a.compensate and a.learned_dir == str(tmp_path)   # the record beside the table
    assert a.latency == 0.0                                             # lockstep: none


def test_the_plant_gets_the_parameters_as_given_and_nothing_of_the_controller():
    sc = Scenario(params={"m": 20.0, "P": -100.0, "valve": "5/2"})
    args = node_args(sc, "plant")
    assert [x for x in args if x.startswith("--param")] == ["--param=m=20.0", "--param=P=-100.0", "--param=valve=5/2"]
    a = _parsed("plant", sc)
    assert a.param == ["m=20.0", "P=-100.0", "valve=5/2"] and a.clock == "lockstep" and a.period == 1.0
    assert not {"--dwell", "--stroke", "--valve", "--compensate"} & set(args)


def test_the_cylinder_is_converted_once_per_scenario(monkeypatch):
    import tools.bench as bench
    calls = []
    real = bench.from_user_units
    monkeypatch.setattr(bench, "from_user_units", lambda v: calls.append(v) or real(v))
    sc = Scenario(params={"m": 20.0}, extend=(0.355, 0.385), retract=(0.045, 0.015),
                  bus=dbc.private_bus_config(1)).validate()
    node_args(sc, "plant"), node_args(sc, "controller"), sc.replace(extend=(0.3, 0.38)).cylinder
    assert len(calls) == 1 and sc.cylinder.m == 20.0
