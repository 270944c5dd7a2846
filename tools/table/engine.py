"""How a table's strokes run: :class:`StrokeRunner`, an explicit object that a caller creates
(or that :func:`tools.table.generate_table`, :func:`tools.table.prove_table`,
:func:`tools.table.falsify_table` and :func:`tools.table.coordinates_for` create for it) and
that is passed down to every search, proof and falsification of one table.

It holds the kernel (``method``, ``rtol``), the engine that runs the strokes
(:mod:`tools.distribute`: None runs them here, in one call a round), the memo of the strokes
already run while the table is made (by value; ``hits`` counts its answers) and the memo of the
exact cliffs found.  Two runners share nothing: two tables made at once (or a test's runner and
the generator's) never answer each other's strokes.  The strokes of a search run through
:meth:`StrokeRunner.strokes`, a :class:`tools.cliff.Strokes` that names its runner.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from firmware_sim.table import TableError
from plant import ParameterError, Solver, simulate_strokes
from plant.options import StrokeOptions
from plant.layout import NMET, NSTATE
from plant.simulate import ADAPTIVE_METHODS, StrokeBatch
from tools import cliff
from tools.cliff import Strokes

__all__ = ["MEMO_K", "StrokeRunner", "RunnerStrokes"]

#: StrokeRunner.check without a rule to compare (an image's runner: its own)
_ANY = "any rule"

#: batches of at most this many strokes per row go through the memo: the strokes of a cycle's
#: states, of the entries on time and late, and of the proof, which a correction round, the
#: whole proof after the screening rounds and the cycle's second round ask again (the
#: k-section's strokes, hardly ever asked twice, pass through it only in rounds this small)
MEMO_K = 4


class StrokeRunner:
    """Runs one table's strokes (see the module docstring).

    ``method``, ``rtol``: the kernel; ``engine``: a :mod:`tools.distribute` engine (None: here);
    ``memo``: remember the strokes run, by value, and the exact cliffs found (False: neither);
    ``memo_k``: only batches of at most this many strokes a row go through the memo."""

    def __init__(self, method: str = "rk4", rtol: float = 1e-8, *, engine=None, memo: bool = True,
                 memo_k: int = MEMO_K, rule=None):
        if method not in ("rk4", "dopri5"):
            raise ParameterError(f"a table's kernel is rk4 or dopri5, got {method!r}")
        if isinstance(rtol, bool) or not isinstance(rtol, (int, float)) or not 1e-12 <= rtol <= 1e-3:
            raise ParameterError(f"rtol must be a number within 1e-12..1e-3, got {rtol!r}")
        if isinstance(memo_k, bool) or not isinstance(memo_k, int) or memo_k < 0:
            raise ParameterError(f"memo_k must be a whole number >= 0, got {memo_k!r}")
        self.method = method
        self.rtol = rtol
        self.engine = engine
        #: a table of programs: the tools.table.program.ProgramRule its strokes run (x1 the braking
        #: coordinate, x2 the braking end); None: the 4/2's strokes
        self.rule = rule
        self.memo_k = memo_k
        #: strokes already run, by value (None: no memo)
        self.memo = {} if memo else None
        #: strokes answered from the memo
        self.hits = 0
        #: strokes asked of this runner, by every :meth:`strokes` of it (the memo's answers too)
        self.counter = [0]
        #: the exact cliffs found: (direction, cylinder, start state, resolution) -> (u_crit,
        #: u_bad); a later search of the same stroke starts there
        self.cliffs = {} if memo else None

    @classmethod
    def for_spec(cls, spec, engine=None, **kw) -> "StrokeRunner":
        """The runner of a table made to ``spec``: its kernel; a robust table's strokes in the
        tasks that a cluster would run (tools.distribute.InlineEngine where no engine is given),
        so that the image is the same."""
        if engine is None and spec.uncertainty is not None:
            from tools.distribute import InlineEngine
            engine = InlineEngine()
        return cls(spec.method, spec.rtol, engine=engine, rule=spec.rule, **kw)

    @classmethod
    def for_image(cls, table, engine=None, **kw) -> "StrokeRunner":
        """The runner of an image's proof: the kernel its metadata names (rk4 where none), an
        engine for a robust image, a memo (a stroke asked twice runs once)."""
        meta = table.metadata
        kern = meta.get("kernel") if isinstance(meta.get("kernel"), dict) else {}
        method, rtol = kern.get("method", "rk4"), kern.get("rtol", 1e-8)
        if method not in ("rk4", "dopri5"):
            raise TableError(f"the image's kernel.method {method!r} is not one of rk4, dopri5")
        if isinstance(rtol, bool) or not isinstance(rtol, (int, float)) or not 1e-12 <= rtol <= 1e-3:
            raise TableError(f"the image's kernel.rtol {rtol!r} is not a number within 1e-12..1e-3")
        if engine is None and isinstance(meta.get("uncertainty"), dict):
            from tools.distribute import InlineEngine
            engine = InlineEngine()
        if "rule" not in kw:
            from .program import ProgramRule
            kw["rule"] = getattr(table, "rule", None) if table.program is None else ProgramRule.from_metadata(meta)
        return cls(method, float(rtol), engine=engine, **kw)

    def check(self, method: str, rtol: float, engine, what: str, rule=_ANY) -> "StrokeRunner":
        """This runner, refused where it would run another kernel than ``what`` (a spec, an image)
        is made with (its method; the tolerance of an adaptive one) or where an ``engine`` is given
        beside it (the runner holds its own)."""
        if (self.method, self.rtol if self.adaptive else None) != (method, rtol if method in ADAPTIVE_METHODS
                                                                    else None):
            raise ParameterError(f"runner runs {self.method} (rtol {self.rtol:g}), {what} is made with {method} "
                                 f"(rtol {rtol:g}): a runner of its kernel (StrokeRunner.for_spec/for_image)")
        if engine is not None and engine is not self.engine:
            raise ParameterError("give engine= or runner=, not both (the runner holds its engine)")
        if rule is not _ANY and rule != self.rule:
            raise ParameterError(f"runner runs {'the 4/2' if self.rule is None else self.rule.template}'s strokes, {what} "
                                 f"is made of {'the 4/2' if rule is None else rule.template}'s")
        return self

    @property
    def adaptive(self) -> bool:
        return self.method in ADAPTIVE_METHODS

    @property
    def k_section(self) -> int | None:
        """Points a k-section round: as few as keep K's rounds where the kernel shares the
        strokes' common start (the adaptive one: a round costs one start and every point's own
        end), K for the fixed-step kernel (which shares the start only in batches of 16 strokes
        or more)."""
        return None if self.adaptive else cliff.K

    def strokes(self, progress=None) -> "RunnerStrokes":
        """A :class:`tools.cliff.Strokes` whose strokes this runner runs, counted in its
        ``counter`` (``progress(n)`` told of every batch)."""
        return RunnerStrokes(self, progress)

    def simulate(self, P, X1, X2, direction: str, Y0, opts: StrokeOptions, k: int, shift=None) -> StrokeBatch:
        """:class:`tools.cliff.Strokes`' simulate: one round's strokes, k per cylinder, cylinder after
        cylinder, with the options ``opts`` (``turn_back``, ``impacts_only``: the adaptive kernel's
        savings; the fixed-step one runs every stroke in full).  A stroke asked
        again (the same cylinder, start state, coordinates and options: every stroke is its own
        computation, whatever batch it is in) is answered from the memo.  ``shift`` (n, ncoords)
        [m]: a table of programs' coordinates each moved that far later (:meth:`ProgramRule.shifted`;
        the 4/2's: its braking start and braking end, (n, 2))."""
        if shift is not None and self.rule is None and np.shape(shift)[-1] != 2:
            raise ParameterError(f"shift: the 4/2's strokes have two coordinates to move (the braking start, the "
                                 f"braking end), got {np.shape(shift)[-1]} a stroke")
        if not self.adaptive:
            opts = replace(opts, turn_back=0.0, impacts_only=False)
        if self.memo is None or k > self.memo_k:
            return self._run(P, X1, X2, direction, Y0, opts, k, shift)
        n = len(P)
        o = opts.broadcast(n)
        keys = [(P[i], float(X1[i]), float(X2[i]), None if Y0 is None else Y0[i].tobytes(), direction,
                 float(o.hold[i]), float(o.latch[i]), float(o.turn_back[i]), bool(o.impacts_only[i]),
                 None if shift is None or not np.any(shift[i]) else shift[i].tobytes())
                for i in range(n)]
        memo = self.memo
        todo = [i for i, key in enumerate(keys) if key not in memo]
        self.hits += n - len(todo)
        if todo:
            t = np.asarray(todo)
            b = self._run([P[i] for i in todo], X1[t], X2[t], direction, None if Y0 is None else Y0[t], o.take(t), 1,
                          None if shift is None else shift[t])
            for j, i in enumerate(todo):
                memo[keys[i]] = (b.metrics[j], b.y0[j], b.y_end[j])
        rows = [memo[key] for key in keys]
        met, y0, y_end = (np.array([r[c] for r in rows]) for c in range(3))
        return StrokeBatch(direction, np.asarray(X1, dtype=float), np.asarray(X2, dtype=float), met, y0, y_end,
                           list(P))

    def _run(self, P, X1, X2, direction, Y0, opts: StrokeOptions, k, shift=None) -> StrokeBatch:
        if opts.per_stroke and not self.adaptive:
            return self._run_each_set(P, X1, X2, direction, Y0, opts, shift)
        solver = Solver(self.method, rtol=self.rtol, t_max=5.0)
        # a table of programs: each stroke's program coordinates (the rule's, each moved ``shift``
        # later), in the x1 slot of a program task (tools.distribute.run_task)
        a1, a2 = X1, X2
        if self.rule is None and shift is not None:
            from .program import shifted
            c = shifted(P, direction, np.stack([X1, X2], axis=1), shift)
            a1, a2 = c[:, 0].copy(), c[:, 1].copy()
        if self.rule is not None:
            a1 = self.rule.coords(P, direction, X1, X2)
            if shift is not None:
                a1 = self.rule.shifted(P, direction, a1, shift)
            a2 = self.rule.program(direction)
        if self.engine is None:
            if self.rule is not None:
                from plant.program import simulate_program
                b = simulate_program(P, a2, a1, solver=solver, options=opts, y0=Y0)
            else:
                b = simulate_strokes(P, a1, a2, direction, solver=solver, options=opts, y0=Y0)
            met, y0, y_end = b.metrics, b.y0, b.y_end
        else:
            from tools.distribute import gather_batch, split_tasks
            tasks = []
            for a, b in split_tasks(k, len(P) // k, self.method):
                sl = slice(a * k, b * k)
                tasks.append((P[sl], a1[sl], a2 if self.rule is not None else a2[sl], direction,
                              None if Y0 is None else Y0[sl], solver, opts.part(a * k, b * k)))
            met, y0, y_end = gather_batch(self.engine.map(tasks))
        return StrokeBatch(direction, np.asarray(X1, dtype=float), np.asarray(X2, dtype=float), met, y0, y_end,
                           list(P))

    def _run_each_set(self, P, X1, X2, direction, Y0, opts: StrokeOptions, shift=None) -> StrokeBatch:
        """The fixed-step kernel takes one set of options a batch: a batch for each set."""
        n = len(P)
        every = np.stack(opts.broadcast(n).values(), axis=1).astype(float)
        sets, which = np.unique(every, axis=0, return_inverse=True)
        met, y0, y_end = np.empty((n, NMET)), np.empty((n, NSTATE)), np.empty((n, NSTATE))
        for j, (h, la, tb, io) in enumerate(sets):
            rows = np.flatnonzero(which.reshape(-1) == j)
            b = self._run([P[i] for i in rows], X1[rows], X2[rows], direction, None if Y0 is None else Y0[rows],
                          StrokeOptions(float(h), float(la), float(tb), bool(io)), 1,
                          None if shift is None else shift[rows])
            met[rows], y0[rows], y_end[rows] = b.metrics, b.y0, b.y_end
        return StrokeBatch(direction, X1, X2, met, y0, y_end, P)


class RunnerStrokes(Strokes):
    """:class:`tools.cliff.Strokes` run by a :class:`StrokeRunner`, which it names (``runner``:
    its kernel's k-section, its memo of cliffs, its memo's hits) and whose ``counter`` it counts
    in."""

    def __init__(self, runner: StrokeRunner, progress=None):
        super().__init__(runner.simulate, progress, runner.counter)
        self.runner = runner
