"""Random frames on every controller and plant id: nothing crashes and every frame is counted."""
import can
from hypothesis import given, settings, strategies as st

import dbc
from firmware_sim import Coordinates, EngineConfig
from firmware_sim.node import ControllerNode
from plant import CylinderParams
from plant.node import PlantModel, PlantNode

IDS = sorted(m.frame_id for m in dbc.database().messages)
frames = st.lists(st.builds(
    lambda i, data, ext: can.Message(arbitration_id=i, data=data, is_extended_id=ext),
    st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)),
    st.binary(min_size=0, max_size=8),
    st.sampled_from([False, False, False, True])), min_size=1, max_size=60)


def _total(net):
    return sum(v for k, v in net.counts.items())


@settings(max_examples=60, deadline=None)
@given(frames)
def test_controller_counts_and_survives_random_frames(batch):
    net = dbc.Network(None, own_names=("ValveCommand", "ControllerStatus"))
    node = ControllerNode(net, Coordinates(0.355, 0.385, 0.045, 0.015),
                          EngineConfig(period=1e-4, spin=0, input_timeout=1.0))
    for i, f in enumerate(batch):
        net.inject(f)
        if i % 7 == 0:
            node.engine.scan()
    node.engine.run(max_scans=node.engine.stats.scans + 3)
    assert _total(net) == len(batch)
    assert net.sent["ValveCommand"] == node.engine.stats.scans


@settings(max_examples=60, deadline=None)
@given(frames, st.sampled_from(["realtime", "lockstep"]))
def test_plant_counts_and_survives_random_frames(batch, clock):
    net = dbc.Network(None, own_names=("PlantKinematics", "PlantPressures", "PlantTemperatures", "PlantStatus"))
    node = PlantNode(net, PlantModel(CylinderParams()), clock, 1e-3)
    for f in batch:
        net.inject(f)
    while not node.commands.empty():
        node._apply(node.commands.get())
    node.model.advance(1e-3)
    node.publish(["PlantKinematics", "PlantPressures", "PlantTemperatures", "PlantStatus"])
    assert _total(net) == len(batch)
    x = node.model.y[4]
    assert node.model.params.x_start - 1e-12 <= x <= node.model.params.x_end + 1e-12


def test_malformed_frames_of_our_ids_are_counted_apart_from_unknown_ones():
    net = dbc.Network(None)
    net.inject(can.Message(arbitration_id=0x110, data=b"\x01", is_extended_id=False))   # short kinematics
    net.inject(can.Message(arbitration_id=0x555, data=b"", is_extended_id=False))
    net.inject(can.Message(arbitration_id=0x110, data=bytes(7), is_extended_id=True))    # wrong id format
    assert net.malformed == 2 and net.unknown == 1
    assert net.latest("PlantKinematics") is None
