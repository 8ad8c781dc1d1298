"""Pseudo-arclength continuation of F(x, lam) = 0 through folds, with located events.

One algorithm for every method that follows a family of equilibria in a scene parameter (the FE
solver and the shooting solver provide adapters: :class:`Problem`). Keller's pseudo-arclength
method: the family is parameterised by its arc length s in an *observed* metric (the scalars of
the equilibrium and the parameter, scaled by the adapter), so that it is followed through folds,
where lam turns back and a natural-parameter continuation fails.

Step: from a point X = (x, lam) with unit tangent T (J T_x + F_lam T_lam = 0, |T|_obs = 1),
predictor X_p = X + h T, corrector Newton on

    F(x, lam) = 0,    T_obs . (y(x, lam) - y(X_p)) = 0        (y: the observed coordinates)

with the bordering algorithm (two solves with the method's own Jacobian per iteration:
J z1 = -F, J z2 = -F_lam). A step is accepted only on the tracked family, never as a silent jump:
the corrector must converge within CORRECTOR_ITERATIONS iterations without growing, stay within
half a step of the predictor, and turn the tangent by less than MAX_TURN (cosine). A rejected step is
halved; an easy one (<= 2 iterations) lets the next grow by 1.5, up to ``max_step``. (An adapter
whose Newton converges more slowly, e.g. with a finite-difference Jacobian, may raise its
``corrector_iterations`` and ``easy_iterations``.)

Folds: the lam-component of the tangent changes sign between two accepted points; the fold is
located by the secant method on T_lam(sigma) along the step (each iterate a corrector from the
previous point and a tangent) until lam changes by less than ``fold_tol`` relative. Events: sign
changes of the adapter's event functions g(x, lam) between two points, located likewise on g;
terminal events end the family (the seal lost, the tension vanishing, the neck closing),
the others are recorded (P_c = 0, a wall crossing). Targets: every crossing of a requested value
of lam gives an output point solved at that exact lam (natural-parameter Newton from the secant
between the two points), once per passage.

Interruptions: an adapter that must stop where it is (a deadline, an evaluation budget) raises
:class:`Interrupted` from any of its methods; the branch followed so far is returned, ended by an
"interrupted" event at the last accepted point whose ``cause`` is the exception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

CORRECTOR_ITERATIONS = 6
MAX_TURN = 0.9              # smallest cosine between successive tangents of an accepted step
GROW, SHRINK = 1.5, 0.5
LOCATE_ITERATIONS = 30


class Stalled(Exception):
    """The continuation cannot take a step (the step fell below its minimum)."""


class Interrupted(Exception):
    """Raised by an adapter to stop the continuation where it is (its deadline passed, its budget of
    evaluations is spent): :func:`continue_family` returns the branch so far, ended by an
    ``Event("interrupted", last point, True, str(exc), cause=exc)``. Raised while the start is
    evaluated, it propagates (there is no branch yet)."""


@dataclass(eq=False)
class Point:
    """A point of the family: state ``x``, parameter ``lam``, unit tangent (``tx``, ``tlam``) in the
    observed metric, arc length ``s`` from the start, and the adapter's ``data`` (e.g. its
    evaluated state, to build an equilibrium from)."""

    x: np.ndarray
    lam: float
    tx: np.ndarray
    tlam: float
    s: float
    data: object = None


@dataclass(eq=False)
class Event:
    """A located event: ``kind`` (the adapter's event name, "fold", "range_end", "stalled",
    "max_steps" or "interrupted"), the point where it happens, whether it ends the family, a note,
    and for "interrupted" the adapter's :class:`Interrupted` exception (``cause``)."""

    kind: str
    point: Point
    terminal: bool
    note: str = ""
    cause: BaseException | None = None


@dataclass
class Branch:
    """The result of one continuation: accepted points in order, located events (folds included)
    in order, the output points at the requested values of lam (with the index of the step they
    fall in), and the event that ended it."""

    points: list = field(default_factory=list)
    events: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    end: Event | None = None


def negate_arclength(branch: Branch) -> None:
    """Negate the arc length of a branch followed backward from a family's start (points, events,
    outputs, end), so that one ordering by s puts both branches of the family in order."""
    seen = set()
    items = list(branch.points) + [e.point for e in branch.events] + [p for _, p in branch.outputs]
    items += [branch.end.point] if branch.end is not None else []
    for point in items:
        if id(point) not in seen:
            seen.add(id(point))
            point.s = -point.s


class Problem:
    """What an adapter provides (override every method).

    ``linearize(x, lam)`` returns (F, solve, data): the residual F (flat array), a function
    ``solve(rhs)`` returning J^-1 rhs for rhs of shape (n,) or (n, k) with J = dF/dx, and any
    data worth keeping with a point. ``parameter_derivative(x, lam)`` returns dF/dlam.
    ``observe(dx, dlam, x, lam)`` maps a change of (x, lam) to the observed coordinates (linear in
    (dx, dlam); it may depend on the base point for scaling). ``events(x, lam, data)`` returns
    {name: (value, terminal)} whose sign changes are events. ``norm(F)`` measures a residual;
    ``tolerance`` is the corrector's, ``corrector_iterations`` its budget per step and a step whose
    corrector needed at most ``easy_iterations`` lets the next one grow."""

    tolerance = 1e-10
    corrector_iterations = CORRECTOR_ITERATIONS
    easy_iterations = 2

    # the two methods each family must supply (the FE, shooting and exact fluid families do, in
    # fe/paths.py, shooter.py and fluid_paths.py): this base class holds only the interface
    def linearize(self, x, lam):
        raise NotImplementedError

    def parameter_derivative(self, x, lam):
        raise NotImplementedError

    def observe(self, dx, dlam, x, lam):
        raise NotImplementedError

    def events(self, x, lam, data) -> dict:
        return {}

    def stall_kind(self, point: "Point") -> str | None:
        """The physical end a continuation that stalled at ``point`` has met (e.g. the tension
        diverging, a closing neck), when the adapter can tell; None: "stalled"."""
        return None

    def norm(self, residual) -> float:
        return float(np.max(np.abs(residual))) if residual.size else 0.0


def _unit_tangent(problem: Problem, x, lam, solve, previous=None, direction: float = 1.0):
    """(tx, tlam) with J tx + F_lam tlam = 0, unit in the observed metric, oriented like the
    previous tangent (or with sign(tlam) = direction)."""
    z = solve(-problem.parameter_derivative(x, lam))
    norm = float(np.linalg.norm(problem.observe(z, 1.0, x, lam)))
    tx, tlam = z / norm, 1.0 / norm
    if previous is not None:
        dot = float(problem.observe(tx, tlam, x, lam) @ problem.observe(previous[0], previous[1], x, lam))
        sign = 1.0 if dot >= 0 else -1.0
    else:
        sign = 1.0 if direction >= 0 else -1.0
    return sign * tx, sign * tlam


def correct(problem: Problem, base: Point, h: float, max_iterations: int | None = None):
    """The corrector from ``base`` along its tangent by ``h``: (x, lam, data, iterations) or None
    (``max_iterations``: default the problem's ``corrector_iterations``)."""
    if max_iterations is None:
        max_iterations = getattr(problem, "corrector_iterations", CORRECTOR_ITERATIONS)
    xp, lp = base.x + h * base.tx, base.lam + h * base.tlam
    ty = problem.observe(base.tx, base.tlam, base.x, base.lam)
    x, lam = xp.copy(), lp
    previous = math.inf
    for iteration in range(max_iterations + 1):
        try:
            residual, solve, data = problem.linearize(x, lam)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            return None
        norm = problem.norm(residual)
        if not math.isfinite(norm) or norm > 4.0 * previous:
            return None
        if norm <= problem.tolerance:
            # on the family, and not far from the predictor (a corrector that travels further
            # than half a step is heading for another family)
            distance = float(np.linalg.norm(problem.observe(x - xp, lam - lp, base.x, base.lam)))
            return (x, lam, data, iteration) if distance <= 0.5 * abs(h) else None
        if iteration == max_iterations:
            return None
        previous = norm
        try:
            z = solve(np.column_stack([-residual, -problem.parameter_derivative(x, lam)]))
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            return None
        z1, z2 = z[:, 0], z[:, 1]
        # bordering: dx = z1 + dlam z2 with the arclength row ty . y(dx, dlam) = -arc
        arc = float(ty @ problem.observe(x - xp, lam - lp, base.x, base.lam))
        a1 = float(ty @ problem.observe(z1, 0.0, base.x, base.lam))
        a2 = float(ty @ problem.observe(z2, 1.0, base.x, base.lam))
        if a2 == 0 or not math.isfinite(a2):
            return None
        dlam = (-arc - a1) / a2
        x, lam = x + z1 + dlam * z2, lam + dlam
    return None


def solve_at(problem: Problem, x, lam, max_iterations: int = 12):
    """Newton at fixed lam from x: (x, data) or None."""
    previous = math.inf
    for _ in range(max_iterations + 1):
        try:
            residual, solve, data = problem.linearize(x, lam)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            return None
        norm = problem.norm(residual)
        if not math.isfinite(norm) or norm > 4.0 * previous:
            return None
        if norm <= problem.tolerance:
            return x, data
        previous = norm
        try:
            x = x + solve(-residual)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
            return None
    return None


def _point(problem: Problem, x, lam, data, s, previous: Point | None, direction=1.0) -> Point:
    _, solve, data = problem.linearize(x, lam)
    prev = (previous.tx, previous.tlam) if previous is not None else None
    tx, tlam = _unit_tangent(problem, x, lam, solve, prev, direction)
    return Point(x=x, lam=lam, tx=tx, tlam=tlam, s=s, data=data)


def _locate(problem: Problem, base: Point, h: float, value_at, v0: float, v1: float, tol: float):
    """The step length sigma in (0, h) where ``value_at(point)`` changes sign (secant / Illinois
    on [0, h], each evaluation a corrector from ``base``): the located Point, or None."""
    a, fa, b, fb = 0.0, v0, h, v1
    best = None
    side = 0
    for _ in range(LOCATE_ITERATIONS):
        sigma = b - fb * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
        if not (min(a, b) < sigma < max(a, b)):
            sigma = 0.5 * (a + b)
        got = correct(problem, base, sigma)
        if got is None:
            sigma = 0.5 * (a + b)
            got = correct(problem, base, sigma)
            if got is None:
                return best
        x, lam, data, _ = got
        point = _point(problem, x, lam, data, base.s + sigma, base)
        f = value_at(point)
        if best is not None and abs(point.lam - best.lam) <= tol * max(1.0, abs(point.lam)) and abs(f) <= abs(fb):
            return point
        best = point
        if f == 0:
            return point
        if (f > 0) == (fb > 0):
            b, fb = sigma, f
            if side == -1:
                fa *= 0.5           # Illinois: keep the bracket shrinking from both sides
            side = -1
        else:
            a, fa = b, fb
            b, fb = sigma, f
            side = 1
        if abs(b - a) <= 1e-14 * h:
            return point
    return best


def continue_family(problem: Problem, x0, lam0: float, *, direction: float, bounds, targets=(),
                    first_step: float = 0.05, min_step: float = 1e-7, max_step: float = 0.5,
                    max_steps: int = 400, fold_tol: float = 1e-10, progress=None) -> Branch:
    """Follow the family through (x0, lam0) (a solution) in the direction of ``direction`` (sign of
    the initial dlam) until it leaves ``bounds`` (lam_min, lam_max), meets a terminal event, stalls
    or takes ``max_steps`` steps. Steps are in the observed metric. See the module docstring.

    ``progress(point)`` is called after each accepted step inside ``bounds`` (it may raise
    :class:`Interrupted`). Returns a :class:`Branch`.
    """
    lo, hi = min(bounds), max(bounds)
    branch = Branch()
    _, solve, data = problem.linearize(x0, lam0)
    current = _point(problem, x0, lam0, data, 0.0, None, direction)
    branch.points.append(current)
    values = problem.events(x0, lam0, data)
    h = first_step
    targets = sorted(set(float(t) for t in targets))
    for target in targets:
        if target == lam0:
            branch.outputs.append((0, current))
    try:
        return _steps(problem, branch, current, values, h, targets, lo, hi, min_step, max_step, max_steps,
                      fold_tol, progress)
    except Interrupted as exc:
        # the adapter stops here: the branch so far, ended at its last accepted point
        branch.end = Event("interrupted", branch.points[-1], True, str(exc), cause=exc)
        return branch


def _steps(problem, branch, current, values, h, targets, lo, hi, min_step, max_step, max_steps, fold_tol,
           progress) -> Branch:
    """The step loop of :func:`continue_family` from its start ``current``."""
    for _ in range(max_steps):
        got = correct(problem, current, h)
        accepted = None
        if got is not None:
            x, lam, data, iterations = got
            try:
                candidate = _point(problem, x, lam, data, current.s + h, current)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError, RuntimeError):
                candidate = None
            if candidate is not None:
                cosine = float(problem.observe(candidate.tx, candidate.tlam, x, lam)
                               @ problem.observe(current.tx, current.tlam, x, lam))
                if cosine >= MAX_TURN:
                    accepted = candidate
        if accepted is None:
            h *= SHRINK
            if h < min_step:
                kind = problem.stall_kind(current) or "stalled"
                branch.end = Event(kind, current, True, f"no step of length >= {min_step:g} converged")
                return branch
            continue
        new_values = problem.events(accepted.x, accepted.lam, accepted.data)
        # a fold: the parameter's tangent component changes sign
        if accepted.tlam * current.tlam < 0:
            fold = _locate(problem, current, h, lambda pt: pt.tlam, current.tlam, accepted.tlam, fold_tol)
            if fold is not None and lo <= fold.lam <= hi:
                branch.events.append(Event("fold", fold, False))
        # events of the adapter, in the order they are met along the step
        met = []
        for name, (value, terminal) in new_values.items():
            before = values.get(name, (value, terminal))[0]
            if before == 0 or value == 0 or (before > 0) != (value > 0):
                met.append((name, terminal, before, value))
        terminal_event = None
        located = []
        for name, terminal, before, value in met:
            where = _locate(problem, current, h,
                            lambda pt, n=name: problem.events(pt.x, pt.lam, pt.data)[n][0], before, value, fold_tol)
            located.append((where.s if where is not None else accepted.s, name, terminal, where or accepted))
        for _, name, terminal, where in sorted(located, key=lambda t: t[0]):
            if not lo <= where.lam <= hi:
                continue        # beyond the range: the range end comes first
            branch.events.append(Event(name, where, terminal))
            if terminal:
                terminal_event = branch.events[-1]
                break
        # outputs at the requested values crossed by this step (before a terminal event)
        stop_s = terminal_event.point.s if terminal_event is not None else math.inf
        for target in targets:
            if (current.lam - target) * (accepted.lam - target) < 0 or accepted.lam == target:
                frac = (target - current.lam) / (accepted.lam - current.lam)
                if current.s + frac * h > stop_s:
                    continue
                guess = current.x + frac * (accepted.x - current.x)
                hit = solve_at(problem, guess, target)
                if hit is not None:
                    branch.outputs.append((len(branch.points), _point(problem, hit[0], target, hit[1],
                                                                     current.s + frac * h, current)))
        if terminal_event is not None:
            branch.end = terminal_event
            branch.points.append(terminal_event.point)
            return branch
        branch.points.append(accepted)
        if not lo <= accepted.lam <= hi:
            bound = hi if accepted.lam > hi else lo
            frac = (bound - current.lam) / (accepted.lam - current.lam)
            hit = solve_at(problem, current.x + frac * (accepted.x - current.x), bound)
            end_point = accepted if hit is None else _point(problem, hit[0], bound, hit[1], current.s + frac * h, current)
            branch.points[-1] = end_point
            branch.end = Event("range_end", end_point, True)
            return branch
        if progress is not None:
            progress(accepted)
        current, values = accepted, new_values
        h = min(h * GROW, max_step) if iterations <= getattr(problem, "easy_iterations", 2) else h
    branch.end = Event("max_steps", current, True, f"stopped after {max_steps} steps")
    return branch
