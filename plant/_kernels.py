"""The compiled stroke drivers, named in one place for their callers (:mod:`plant.simulate`,
:mod:`plant.node`, the tests and benchmarks).

Private: :mod:`plant.simulate` is the public face.  Each driver runs one cylinder; the batch
drivers run many in parallel threads (``prange``).  The modules, by what they drive:

- :mod:`plant._track`: what a driver keeps of a stroke (region, tracking, record, metrics);
- :mod:`plant._events`: the contact events (stop, cushion edge, breakaway, stick), one
  definition each, made for any driver's step function by ``make_events``, and the tests of a
  flow reversal;
- :mod:`plant._fixed`: the fixed-step core (the RK step, its locators and events, ``advance``,
  the hold after the arrival);
- :mod:`plant._event_mode`: every switching located inside the step (shared work, batches);
- :mod:`plant._timed`: the same for a valve with dead times and a moving spool;
- :mod:`plant._sampled`: a controller that decides at scan instants (and compensates);
- :mod:`plant._adaptive`: the adaptive embedded pair (dopri5) for every valve.
"""
from __future__ import annotations

from ._event_mode import batch_branches, batch_event, no_watch, prefix_states, stroke_event  # noqa: F401
from ._events import EQUILIBRIUM  # noqa: F401
from ._fixed import advance  # noqa: F401
from ._sampled import END_SWITCH_BAND, NCOMP, batch_sampled, cycle_sampled, predict_crossing  # noqa: F401
from ._timed import advance_timed, batch_timed, stroke_timed  # noqa: F401
from ._track import new_track  # noqa: F401
from .layout import (M_BACK, M_EVENTS, M_IMPMAX, M_NIMPACT, M_NREC, M_REACHED, M_REBOUND, M_STEPS,  # noqa: F401
                     M_TBRAKE, M_TEND, M_TMOTION, M_TWINDOW, M_VALVE, M_VFINAL, M_VMAX, M_VSWITCH, M_XBRAKE, NMET,
                     NRESUME,
                     NTRACK, RECW, RS_ON, RS_TBRAKE, RS_XBRAKE, TK_IMPSTOP, TK_IMPT, TK_IMPV, TK_NIMPACT)
