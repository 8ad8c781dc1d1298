"""Running one fuzz case under a time limit and naming how it ended.

Every case ends in one outcome of the project's vocabulary (:mod:`femcapsule.errors`):

* ``ok``: solved, and every equilibrium verified by :func:`femcapsule.checks.check_result`;
* ``invalid`` / ``infeasible`` / ``not_converged``: a named femcapsule error (SceneError,
  InfeasibleGeometry, NotConverged), which is an acceptable ending;
* ``time_limit``: the case overran its time limit -- a hang, a failure;
* ``internal_error``: another exception, or a result the checks found wrong (detail
  "wrong result") -- a bug, a failure.
"""

from __future__ import annotations

import contextlib
import copy
import signal
import threading
import time
from dataclasses import dataclass, field

from femcapsule.checks import check_result
from femcapsule.errors import INTERNAL_ERROR, NAMED_ERRORS, OK, TIME_LIMIT, SceneError, outcome_of
from femcapsule.scene import Scene
from femcapsule.solve import solve

ACCEPTABLE = (OK,) + NAMED_ERRORS  # a verified solution or a named femcapsule error
FAILURES = (TIME_LIMIT, INTERNAL_ERROR)
PLANTED_TOLERANCE = 1e-6  # relative distance of a planted P_c from a returned one
WRONG_RESULT = "wrong result"  # the detail of an internal_error found by the checks


class CaseTimeout(BaseException):
    """Raised inside a case that overran its time limit (a BaseException so solvers' broad
    ``except Exception`` handlers cannot swallow it)."""


@contextlib.contextmanager
def time_limit(seconds: float | None):
    """Raise CaseTimeout in the block after ``seconds`` of wall time (SIGALRM; POSIX main thread).

    Where SIGALRM is unavailable (Windows, non-main thread) the block runs without a limit.
    A C routine that never returns to Python cannot be interrupted this way.
    """
    usable = (seconds and hasattr(signal, "setitimer")
              and threading.current_thread() is threading.main_thread())
    if not usable:
        yield
        return

    def expire(signum, frame):
        raise CaseTimeout(f"time limit of {seconds:g} s exceeded")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class Outcome:
    """How one case ended.

    status : one of femcapsule.errors.OUTCOMES;
    detail : the SceneError key (invalid), the exception type or "wrong result" (internal_error);
    error : the exception's class name (None for ok and a wrong result);
    message : first line of the error or of the first violation;
    method : the solver used (ok, wrong result); solutions : number of equilibria;
    violations : the failed checks (a wrong result); seconds : wall time;
    planted : "found" / "missed" for a planted fluid case, else None.
    """

    status: str
    detail: str | None = None
    error: str | None = None
    message: str = ""
    method: str | None = None
    solutions: int = 0
    violations: list = field(default_factory=list)
    seconds: float = 0.0
    planted: str | None = None

    @property
    def failed(self) -> bool:
        """A hang or a bug (not a verified solution, not a named femcapsule error)."""
        return self.status in FAILURES


def classify(exc: BaseException) -> Outcome:
    """The Outcome of a case that raised ``exc``."""
    name = type(exc).__name__
    text = (str(exc).splitlines() or [""])[0]
    if isinstance(exc, CaseTimeout):
        return Outcome(TIME_LIMIT, error=name, message=text)
    status = outcome_of(exc)
    if isinstance(exc, SceneError):
        return Outcome(status, detail=exc.key, error=name, message=text)
    return Outcome(status, detail=name if status == INTERNAL_ERROR else None, error=name, message=text)


def run_case(scene_dict: dict, time_limit_s: float | None = 20.0, planted: float | None = None) -> Outcome:
    """``Scene.from_dict`` then ``solve`` then :func:`check_result`, under a time limit.

    With ``planted`` (the known P_c of a planted fluid scene) the outcome records whether an
    equilibrium with that P_c (relative PLANTED_TOLERANCE) was returned. Never raises (except
    KeyboardInterrupt); every ending is an Outcome.
    """
    start = time.perf_counter()
    try:
        with time_limit(time_limit_s):
            result = solve(Scene.from_dict(copy.deepcopy(scene_dict)))
            violations = check_result(result)
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 -- classifying every ending is the point
        out = classify(exc)
        out.seconds = time.perf_counter() - start
        out.planted = None if planted is None else "missed"
        return out
    seconds = time.perf_counter() - start
    found = None
    if planted is not None:
        found = "found" if any(abs(eq.internal_pressure_ratio - planted) <= PLANTED_TOLERANCE * planted
                               for eq in result.solutions) else "missed"
    if violations:
        return Outcome(INTERNAL_ERROR, detail=WRONG_RESULT, message=violations[0], method=result.method,
                       solutions=len(result.solutions), violations=violations, seconds=seconds, planted=found)
    return Outcome(OK, method=result.method, solutions=len(result.solutions), seconds=seconds, planted=found)


def run_cases(cases, time_limit_s: float | None = 20.0, progress=None) -> list[Outcome]:
    """:func:`run_case` over ``cases`` (dicts from ``generator.generate_cases``); ``progress``, if
    given, is called as ``progress(i, case, outcome)`` after each case."""
    outcomes = []
    for i, case in enumerate(cases):
        outcomes.append(run_case(case["scene"], time_limit_s, case.get("planted")))
        if progress:
            progress(i, case, outcomes[-1])
    return outcomes
