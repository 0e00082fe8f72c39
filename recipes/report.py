"""Pool any mix of ``results.json`` into one report: tables with intervals over seeds, paired
comparisons, bars per task and encoder, sample-complexity curves.

    python -m recipes.report multirun/compare/2026-12-17_10-00-00          # a Hydra multirun over seeds / tasks
    python -m recipes.report outputs/sample_complexity/reach_block/... runs/other --out reports/all

Runs that differ only in their seed are pooled (success over seeds x variations; the seed is the
unit that was trained: a seed-level t interval over per-seed rates, paired t tests over per-seed
differences); different tasks, demo counts, splits or configs stay apart.
Every results.json is checked as it is read (``mvp_tr.results.document.read_results``): a damaged one, or an
output folder that cannot be written, is one ``error: ...`` line and exit code 2.
Writes ``report.md``, ``success.png`` and ``sample_complexity_<task>.png`` (where a config was run
at several demo counts) into ``--out`` (default: the first folder) and prints the report's path.
"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> None:
    """The command line (``python -m recipes.report``, ``mvp-report``): :func:`mvp_tr.reports.study.report`."""
    prog = "mvp-report" if os.path.basename(sys.argv[0]) == "mvp-report" else "python -m recipes.report"
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", help="folders searched recursively for results.json, or results.json files")
    parser.add_argument("--out", default=None, help="output folder (default: the first folder given)")
    parser.add_argument("--title", default="Study report")
    args = parser.parse_args(argv)

    from recipes.cli import user_errors

    with user_errors():
        from mvp_tr.reports.study import report

        path = report(args.runs, args.out, title=args.title)  # prints "<n> runs pooled"
    print(path)


if __name__ == "__main__":
    main()
