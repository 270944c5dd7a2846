"""The switching-coordinate table: generation over a grid of cylinders, the proof that the
controller's lookup is safe between the grid's nodes, the generalised relation, and the files
people and flash tools read (Intel HEX, raw binary, CSV, JSON).

**The package.**  :mod:`.spec` (what a table is made for: :class:`GridSpec`, :class:`TableResult`),
:mod:`.engine` (how its strokes run: :class:`StrokeRunner`, the kernel, the engine and the memo of
one table, which the entry points make or a caller passes as ``runner=``), :mod:`.entries` (the
cliffs and entries of a batch of cylinders), :mod:`.bound` (the bound over the cells and the
refinement), :mod:`.proof` (the proof between the nodes, the falsification's glue, the promise),
:mod:`.generation` (:func:`generate_table`, :func:`coordinates_for`), :mod:`.image` (the image's
micrometre grid and its files), :mod:`.relation` (the generalised relation).  Every public name
(``__all__``) is imported from here, and the private ones the tests use; the old module's
incidental imports (``Braking``, ``TableError``, ``pack``, ...) are their own modules'.

**What an entry is.**  For every grid point and both directions the braking start (braking to
the end of the stroke, or to ``GridSpec.braking_end`` before it) is found from the braking distance u (from the end the stroke runs to):

* u_crit, the cliff of docs/model.md: the largest braking distance with which the piston still
  arrives without turning back (it stops short, turns back and hits hard beyond it);
* u_target, the braking distance that gives the target final velocity (just below u_crit);
* the entry u = min(u_target + delta, u_crit - clearance), delta the travel of one scan period
  plus the transport latency at the braking speed: the margin moves the braking start earlier
  so that a controller switching late by up to delta lands near the target, but never closer
  to the cliff than ``cliff_clearance``.  At the paper's cylinder the target lies only
  0.03-0.14 mm above the cliff and delta is 0.4-0.7 mm, so the clearance decides: **switching
  one scan plus the latency late arrives at up to about 0.12 m/s, not at the target**.  The
  table states both figures per entry (on time and at the latest switching) and the largest
  impact of either, including the impacts after the arrival; closing that window is the
  timestamped valve output's job, not the table's.

**Cycles.**  An entry holds for the cycle the table is generated for (``GridSpec.dwell``: the
dwell between strokes, or None for strokes from rest): the braking distance must be safe from
every state a stroke of that cycle starts in (the first extend from rest, the later ones from the
state the retract and the dwell leave; the retract after each of those), so u_crit is the
smallest and u_target the largest over those states.

**Between the nodes.**  The controller interpolates the braking distances trilinearly (see
``firmware_sim.table.CoordinateTable.lookup``).  The cliff is not linear in stroke, mass and
pressure, and no simple transform makes it so (interpolating u, u/L, log u, sqrt u or u/sqrt(m)
all miss the cliff by up to 0.2-0.7 mm on a 50 mm x 50 kg grid), so safety between the nodes is
shown by simulation and enforced by construction: :func:`prove_table` looks up the controller's
own coordinates at every cell's centre and at ``proof_points`` random points per cell and
simulates each of them, from each starting state of the cycle, with the braking start moved a
further ``cliff_clearance`` towards the cliff (it must still arrive without turning back), on
time and at the latest switching.  Where a point fails, the cliff there is located and the
cell's eight nodes are lowered by the deficit (biasing the cell towards its safe side: a
smaller braking distance is always on the safe side of the cliff), and the proof runs again;
no image is written unless every point is safe.  The rounds that look for cells to lower
*screen* (``prove_table(screen=True)``: only the strokes near the cliff and those that lead
from one start state of the cycle to the next); the whole proof runs once they pass, answering
those strokes from the generator's memo.  ``pneumohil table verify --simulate`` repeats
the proof on any image.

**Robust tables.**  With ``GridSpec.uncertainty`` (:class:`tools.robust.UncertaintySet`) every
grid point stands for all the plants of the set (its corners, centre and samples), simulated side
by side in the same batches (plant-major): an entry takes the smallest cliff, the largest target
and the largest late travel over all of them and all the cycle's start states, its figures are
the worst over them, and the proof simulates every point for every plant.  The image records the
set, and :func:`prove_table` reads it back from there.

The whole grid runs batched: every bisection round is one batch over all grid points; with an
engine (:mod:`tools.distribute`) each round is cut into tasks that run here or on a cluster.
"""

from __future__ import annotations

from .bound import BoundedGrid  # noqa: F401
from .engine import MEMO_K, RunnerStrokes, StrokeRunner  # noqa: F401
from .entries import _cylinder_data, _grid_keys  # noqa: F401
from .generation import _coordinates_for, coordinates_for, generate_table  # noqa: F401
from .image import IMAGE_RESOLUTION, load_image, read_image, table_rows, write_outputs  # noqa: F401
from .proof import (CORRECTION_EXTRA, DEFICIT_RESOLUTION, FALSIFY_PER_CELL, ProofResult, _lower_cells,  # noqa: F401
                    falsify_table, prove_table)
from .relation import FEATURES, fit_relation  # noqa: F401
from .spec import BRAKING_END_MAX, COMPENSATED_WINDOW, GENERATOR, GridSpec, TableResult  # noqa: F401
from plant import CylinderParams  # noqa: F401,E402  (tools.table.CylinderParams, as before the split)

__all__ = ["GridSpec", "TableResult", "generate_table", "prove_table", "falsify_table", "ProofResult", "fit_relation",
           "write_outputs", "read_image", "load_image", "coordinates_for", "GENERATOR", "StrokeRunner"]
