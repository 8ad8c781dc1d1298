"""Command line of the fuzz report: ``python -m tests.fuzz --cases 1000 --seed 0 --time-limit 20``.

Run from the repository root. Prints a markdown table of outcomes (:mod:`tests.fuzz.report`) on
stdout and a progress bar on stderr (tqdm: cases done, failures so far; ``--no-progress`` turns it
off); exit status 1 if any case failed (time_limit or internal_error), else 0.
"""

from __future__ import annotations

import argparse
import json
import sys

from .generator import available_shear_methods, generate_cases
from .report import markdown_table
from .runner import run_cases


def progress_bar(total: int, enabled: bool = True):
    """The fuzzer's tqdm bar on stderr (cases)."""
    from tqdm import tqdm

    return tqdm(total=total, desc="fuzz", unit="case", file=sys.stderr, disable=not enabled, dynamic_ncols=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.fuzz",
                                     description="Fuzz femcapsule: generated scenes, each verified or a named error.")
    parser.add_argument("--cases", type=int, default=2000, help="number of generated scenes")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generator (same seed, same cases)")
    parser.add_argument("--time-limit", type=float, default=20.0, help="seconds per case before it counts as a hang")
    parser.add_argument("--show", type=int, default=10, help="failing cases to list under the table")
    parser.add_argument("--no-shear", action="store_true", help="generate fluid scenes only")
    parser.add_argument("--dump", help="write the failing cases (scene dicts, as JSON lines) to this file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = parser.parse_args(argv)
    methods = () if args.no_shear else available_shear_methods()
    cases = generate_cases(args.cases, args.seed, methods)
    bar = progress_bar(len(cases), enabled=not args.no_progress)
    failures = 0

    def advance(i, case, outcome):
        nonlocal failures
        failures += outcome.failed
        bar.set_postfix_str(f"{failures} failed" if failures else "no failure", refresh=False)
        bar.update(1)

    try:
        outcomes = run_cases(cases, args.time_limit, progress=advance)
    finally:
        bar.close()
    print(f"femcapsule fuzzing: {args.cases} cases, seed {args.seed}, time limit {args.time_limit:g} s per case, "
          f"shear methods: {', '.join(methods) or 'none'}\n")
    print(markdown_table(outcomes, cases, args.show))
    if args.dump:
        with open(args.dump, "w", encoding="utf-8") as fh:
            for case, o in zip(cases, outcomes):
                if o.failed:
                    fh.write(json.dumps({"case": case, "outcome": o.__dict__}, default=repr) + "\n")
    return 1 if any(o.failed for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
