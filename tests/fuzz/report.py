"""The markdown report of a fuzz run: one row per outcome, detail rows under it."""

from __future__ import annotations

from collections import Counter

from femcapsule.errors import INFEASIBLE, INTERNAL_ERROR, INVALID, NOT_CONVERGED, OK, TIME_LIMIT

from .runner import PLANTED_TOLERANCE

# what each outcome means in a fuzz run, for the table's first column
MEANING = {
    OK: "verified: all checks passed",
    INVALID: "SceneError",
    INFEASIBLE: "InfeasibleGeometry",
    NOT_CONVERGED: "NotConverged",
    TIME_LIMIT: "a hang: over the time limit -- FAILURE",
    INTERNAL_ERROR: "a bug: another exception or a wrong result -- FAILURE",
}


def _by_count(counter: Counter):
    """Items of ``counter``, most frequent first (ties in name order)."""
    return sorted(counter.items(), key=lambda kv: (-kv[1], str(kv[0])))


def markdown_table(outcomes, cases=None, show: int = 10, keys: int = 12) -> str:
    """Markdown summary of a run: counts per outcome, with detail rows (equilibria per method for
    ok, the ``keys`` most frequent SceneError keys for invalid, the exception type or "wrong
    result" for internal_error), then the first ``show`` failing cases, the planted fluid
    equilibria recovered, and the slowest case. ``cases`` (from ``generate_cases``, same order
    as ``outcomes``) adds each failing case's index and mutations."""
    n = len(outcomes)
    pct = lambda k: f"{100.0 * k / n:.1f} %" if n else "-"  # noqa: E731
    lines = ["| outcome | detail | cases | share |", "| --- | --- | ---: | ---: |",
             f"| **tried** | | {n} | 100 % |"]
    for status, meaning in MEANING.items():
        these = [o for o in outcomes if o.status == status]
        lines.append(f"| **{status}** ({meaning}) | | {len(these)} | {pct(len(these))} |")
        if status == OK:
            for method, k in sorted(Counter(o.method for o in these).items()):
                eqs = sum(o.solutions for o in these if o.method == method)
                lines.append(f"| | method {method} ({eqs} equilibria) | {k} | {pct(k)} |")
        elif status == INVALID:
            ranked = _by_count(Counter(o.detail for o in these))
            for key, k in ranked[:keys]:
                lines.append(f"| | key `{key}` | {k} | {pct(k)} |")
            rest = ranked[keys:]
            if rest:
                k = sum(k for _, k in rest)
                lines.append(f"| | {len(rest)} other keys | {k} | {pct(k)} |")
        elif status == INTERNAL_ERROR:
            for detail, k in _by_count(Counter(o.detail for o in these)):
                lines.append(f"| | {detail} | {k} | {pct(k)} |")
    failed = [(i, o) for i, o in enumerate(outcomes) if o.failed]
    if failed and show:
        lines += ["", "First failing cases (index: outcome: detail: message [mutations]):", ""]
        for i, o in failed[:show]:
            mutations = f" [{'; '.join(cases[i]['mutations'])}]" if cases else ""
            lines.append(f"- {cases[i]['index'] if cases else i}: {o.status}: {o.detail or o.error}: "
                         f"{o.message[:160]}{mutations}")
    planted = [o for o in outcomes if o.planted]
    if planted:
        found = sum(o.planted == "found" for o in planted)
        lines += ["", f"Planted fluid equilibria (unmutated planted scenes, P_c known): {found} of {len(planted)} "
                      f"recovered to {PLANTED_TOLERANCE:g} relative."]
        missed = [(i, o) for i, o in enumerate(outcomes) if o.planted == "missed"]
        for i, o in missed[:show]:
            lines.append(f"- missed {cases[i]['index'] if cases else i}: planted P_c = "
                         f"{cases[i]['planted'] if cases else '?'}: {o.status} {o.message[:120]}")
    slow = max(outcomes, key=lambda o: o.seconds) if outcomes else None
    if slow is not None:
        lines += ["", f"Slowest case: {slow.seconds:.2f} s ({slow.status}); total "
                      f"{sum(o.seconds for o in outcomes):.1f} s."]
    return "\n".join(lines)
