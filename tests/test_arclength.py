"""femcapsule.arclength on curves with known folds, events and crossings."""

import math

import numpy as np
import pytest

from femcapsule import arclength


class Scalar(arclength.Problem):
    """F(x, lam) = f(x) - lam for a scalar x: the family lam = f(x), folds where f'(x) = 0."""

    tolerance = 1e-13

    def __init__(self, f, df, events=None):
        self.f, self.df, self._events = f, df, events or {}

    def linearize(self, x, lam):
        d = self.df(x[0])
        return np.array([self.f(x[0]) - lam]), (lambda rhs: np.asarray(rhs) / d), None

    def parameter_derivative(self, x, lam):
        return np.array([-1.0])

    def observe(self, dx, dlam, x, lam):
        return np.array([dx[0], dlam])

    def events(self, x, lam, data):
        return {name: (g(x[0], lam), terminal) for name, (g, terminal) in self._events.items()}


def cubic():
    return Scalar(lambda x: x**3 - 3 * x, lambda x: 3 * x**2 - 3)


def test_folds_of_an_s_curve_are_located():
    """lam = x^3 - 3x has folds at x = -1 (lam = 2) and x = 1 (lam = -2): both located to 1e-10,
    in order, and the family is followed through both to the range end."""
    branch = arclength.continue_family(cubic(), np.array([-3.0]), -18.0, direction=1.0, bounds=(-20.0, 20.0),
                                       first_step=0.1, max_step=0.5)
    folds = [e for e in branch.events if e.kind == "fold"]
    assert [round(e.point.lam, 9) for e in folds] == [2.0, -2.0]
    assert abs(folds[0].point.x[0] + 1.0) < 1e-5 and abs(folds[1].point.x[0] - 1.0) < 1e-5
    assert branch.end.kind == "range_end" and branch.end.point.lam == 20.0
    assert abs(branch.end.point.x[0] ** 3 - 3 * branch.end.point.x[0] - 20.0) < 1e-12
    xs = [p.x[0] for p in branch.points]
    assert all(b > a for a, b in zip(xs, xs[1:]))     # x grows monotonically: never a jump back


def test_every_passage_of_a_target_is_an_output():
    """lam = 0 is crossed three times on the S-curve (x = -sqrt 3, 0, sqrt 3): three outputs."""
    branch = arclength.continue_family(cubic(), np.array([-3.0]), -18.0, direction=1.0, bounds=(-20.0, 20.0),
                                       targets=[0.0])
    hits = sorted(p.x[0] for _, p in branch.outputs)
    np.testing.assert_allclose(hits, [-math.sqrt(3), 0.0, math.sqrt(3)], atol=1e-12)
    assert all(p.lam == 0.0 for _, p in branch.outputs)


def test_terminal_event_ends_the_family_where_it_is_located():
    """An event g = x (sign change at x = 0, lam = 0) that is terminal stops the family there."""
    problem = Scalar(lambda x: x**3 - 3 * x, lambda x: 3 * x**2 - 3, {"crossing": (lambda x, lam: x, True),
                                                                     "info": (lambda x, lam: x + 1.5, False)})
    branch = arclength.continue_family(problem, np.array([-3.0]), -18.0, direction=1.0, bounds=(-20.0, 20.0))
    kinds = [e.kind for e in branch.events]
    assert kinds == ["info", "fold", "crossing"]
    assert branch.end.kind == "crossing" and abs(branch.end.point.x[0]) < 1e-9
    assert abs(branch.events[0].point.x[0] + 1.5) < 1e-9


class Circle(arclength.Problem):
    """x1^2 + x2^2 = 1 + lam^2 ... a 2-d state: F = (x1^2 + lam^2 - 1, x2 - x1 lam)."""

    tolerance = 1e-13

    def linearize(self, x, lam):
        jac = np.array([[2 * x[0], 0.0], [-lam, 1.0]])
        return np.array([x[0] ** 2 + lam**2 - 1.0, x[1] - x[0] * lam]), (lambda rhs: np.linalg.solve(jac, rhs)), None

    def parameter_derivative(self, x, lam):
        return np.array([2 * lam, -x[0]])

    def observe(self, dx, dlam, x, lam):
        return np.array([dx[0], dx[1], dlam])


def test_circle_turns_at_both_folds():
    """x1^2 + lam^2 = 1: folds at lam = 1 and lam = -1, followed all the way round (2-d state,
    a genuine Jacobian solve with several right-hand sides)."""
    start = np.array([math.sqrt(0.75), 0.5 * math.sqrt(0.75)])
    branch = arclength.continue_family(Circle(), start, 0.5, direction=1.0, bounds=(-2.0, 2.0), max_steps=200,
                                       max_step=0.2)
    folds = [e.point.lam for e in branch.events if e.kind == "fold"]
    assert folds[:2] == pytest.approx([1.0, -1.0], abs=1e-10)


def test_stalls_instead_of_jumping():
    """Where the problem cannot be evaluated (lam > 0.5 here) the family ends with a "stalled"
    event at the last point reached, not with an exception or a jump."""

    class Wall(Scalar):
        def linearize(self, x, lam):
            if lam > 0.5:
                raise ArithmeticError("beyond the wall")
            return super().linearize(x, lam)

    branch = arclength.continue_family(Wall(lambda x: x, lambda x: 1.0), np.array([0.0]), 0.0, direction=1.0,
                                       bounds=(-1.0, 1.0), min_step=1e-6)
    assert branch.end.kind == "stalled" and 0.5 - 1e-5 < branch.end.point.lam <= 0.5
