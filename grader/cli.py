"""Command line of the grader (``python -m grader`` or ``course-grader``).

``assign SOURCE [--check]``
    Write (or check) the student notebook of a session source (:mod:`grader.assign`).
``grade SESSION SUBMISSIONS --out OUT [--jobs N | --scheduler ADDRESS] [--timeout S] [--force] [--sandbox auto|bwrap|none] [--solutions DIR]``
    Grade a folder of submissions (:mod:`grader.batch`). SESSION is a session id (``H01``)
    or a notebook name (``bakery``) looked up in the solutions folder. The submissions run
    in ``N`` local processes, or with ``--scheduler tcp://HOST:8786`` on the workers of an
    existing Dask cluster (:mod:`grader.cluster`; needs the ``cluster`` extra). The two give
    the same files, and either can resume a batch the other started. ``--jobs`` is refused
    with ``--scheduler``: the workers' threads set how many submissions run at once.

Exit status: 0 whenever the batch completed, whatever the grades; 2 for usage errors
(unknown session, missing folder, bad option); 1 when the grader itself fails (for example
the solution notebook does not answer every question, ``--sandbox bwrap`` cannot work, or
the Dask scheduler cannot be reached).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from grader import skip_unused_import_cost


def _default_solutions() -> Path:
    """``./solutions`` if it exists, else the ``solutions/`` of the checkout holding ``course``."""
    here = Path.cwd() / "solutions"
    if here.is_dir():
        return here
    from grader.sandbox import repository_root

    root = repository_root()
    return root / "solutions" if root is not None else here


def _grade_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m grader grade",
                                     description="Grade a folder of submissions of one session.")
    parser.add_argument("session", help="session id (H01) or notebook name (bakery)")
    parser.add_argument("submissions", type=Path,
                        help="folder of <student>.ipynb files or <student>/<any>.ipynb folders")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--jobs", type=int, default=None,
                        help="submissions graded at once (default: number of cores)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="grade on the workers of this Dask scheduler (tcp://host:8786) "
                             "instead of local processes")
    parser.add_argument("--timeout", type=float, default=60.0,
                        help="seconds per cell (default 60); the notebook gets ten times that")
    parser.add_argument("--force", action="store_true", help="regrade up-to-date submissions too")
    parser.add_argument("--sandbox", choices=("auto", "bwrap", "none"), default="auto",
                        help="isolation of the kernels (default auto: bwrap when it works)")
    parser.add_argument("--solutions", type=Path, default=None,
                        help="folder of the session sources (default ./solutions)")
    return parser


def main_grade(argv: list[str]) -> int:
    """The ``grade`` command; returns the exit status."""
    from grader import authoring, batch

    parser = _grade_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    if args.jobs is not None and args.jobs < 1:
        parser.print_usage(sys.stderr)
        print("error: --jobs must be at least 1", file=sys.stderr)
        return 2
    if args.jobs is not None and args.scheduler is not None:
        parser.print_usage(sys.stderr)
        print("error: --jobs does not apply with --scheduler (each Dask worker runs as many "
              "submissions at once as it has threads: start workers with --nthreads)",
              file=sys.stderr)
        return 2
    if args.timeout <= 0:
        print("error: --timeout must be positive", file=sys.stderr)
        return 2
    solutions = args.solutions if args.solutions is not None else _default_solutions()
    try:
        session = authoring.find_session(args.session, solutions)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.submissions.is_dir():
        print(f"error: submissions folder {args.submissions} does not exist", file=sys.stderr)
        return 2
    try:
        results = batch.grade_folder(session, args.submissions, args.out, jobs=args.jobs,
                                     cell_timeout=args.timeout, sandbox=args.sandbox,
                                     force=args.force, scheduler=args.scheduler)
    except (batch.GradingError, RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    counts: dict[str, int] = {}
    for row in results:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items())) or "no submissions"
    print(f"graded {len(results)} submission(s) of {session.session_id}: {summary}; "
          f"see {args.out / 'grades.csv'}")
    unfinished = sum(1 for row in results if row.get("transient"))
    if unfinished:
        print(f"note: {unfinished} submission(s) could not be graded because of the grading "
              "machinery (their message says why); fix it and rerun the same command to grade "
              "them", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: dispatch to ``assign`` or ``grade``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    skip_unused_import_cost()
    commands = {"assign": None, "grade": main_grade}
    if not argv or argv[0] not in commands:
        print("usage: python -m grader {assign,grade} ...\n"
              "  assign SOURCE [--check]   write or check the student notebook\n"
              "  grade SESSION SUBMISSIONS --out OUT [--jobs N | --scheduler ADDRESS]\n"
              "        [--timeout S] [--force] [--sandbox auto|bwrap|none] [--solutions DIR]",
              file=sys.stderr)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    if argv[0] == "assign":
        from grader.assign import main_assign

        return main_assign(argv[1:])
    return main_grade(argv[1:])
