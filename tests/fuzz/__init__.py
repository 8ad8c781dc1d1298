"""Fuzzing femcapsule: generate scenes across the whole input space, run each under a time limit,
name how it ended.

A solver people trust never returns a wrong number quietly. Every scene, however malformed, must
end within a time limit in either

* a *verified* solution (outcome ``ok``): every equilibrium passes
  :func:`femcapsule.checks.check_equilibrium` (area and volume bookkeeping, the axial force
  balance along the profile, Lcyl >= 0, the rim at r = rc, the shear law, finite numbers
  everywhere in ``to_dict()``, the profile table and the JSON text), or
* a named femcapsule error: ``invalid`` (SceneError, with the offending key), ``infeasible``
  (InfeasibleGeometry) or ``not_converged`` (NotConverged).

Anything else is a failure: ``time_limit`` (a hang) or ``internal_error`` (another exception
type, a NaN or infinity, a violated constraint, an empty solution list).

The pieces: :mod:`.generator` (choosers, plausible scenes, mutations), :mod:`.toml_writer` (a
scene dict as TOML text, for the command-line tests), :mod:`.runner` (time limit, one case, its
Outcome), :mod:`.report` (the markdown table). ``tests/test_fuzz.py`` drives the generator with
hypothesis; the report is printed by (from the repository root)::

    python -m tests.fuzz --cases 2000 --seed 0 [--time-limit 20] [--show 10]
"""

from .generator import RandomChooser, available_shear_methods, generate_cases, generate_scene, magnitude
from .report import markdown_table
from .runner import ACCEPTABLE, FAILURES, CaseTimeout, Outcome, classify, run_case, run_cases, time_limit
from .toml_writer import toml_text

__all__ = [
    "ACCEPTABLE", "FAILURES", "CaseTimeout", "Outcome", "RandomChooser", "available_shear_methods", "classify",
    "generate_cases", "generate_scene", "magnitude", "markdown_table", "run_case", "run_cases", "time_limit",
    "toml_text",
]
