"""Command line of the grader (``python -m grader`` or ``course-grader``): one module per command.

``assign SOURCE [--check]``
    Write (or check) the student notebook of a session source (:mod:`grader.assign`).
``grade SESSION SUBMISSIONS --out OUT [--jobs N | --scheduler ADDRESS] [--timeout S] [--force] [--sandbox auto|bwrap|none] [--solutions DIR] [--roster CSV] [--layout L] [--student ID]... [--gradebook DB]``
    Grade the submissions of one session (:mod:`grader.batch`). SESSION is a session id
    (``H01``) or a notebook name (``bakery``) looked up in the solutions folder.
    SUBMISSIONS is a Moodle or Canvas "download all submissions" (the zip, or its folder),
    first collected into ``OUT/submissions`` by :mod:`grader.lms`, or a plain folder of
    ``<student>.ipynb`` files or ``<student>/`` folders. With ``--roster``, who sent nothing
    gets a ``missing`` row; with ``--gradebook``, the grades are recorded in the course's
    gradebook (:mod:`grader.gradebook`). The submissions run in ``N`` local processes, or
    with ``--scheduler tcp://HOST:8786`` on the workers of an existing Dask cluster
    (:mod:`grader.cluster`; needs the ``cluster`` extra). The two give the same files, and
    either can resume a batch the other started. ``--jobs`` is refused with
    ``--scheduler``: the workers' threads set how many submissions run at once.
``gradebook DB ...``
    The course's gradebook: record a batch, show, manual points, weights, exports for
    Moodle and Canvas (:func:`grader.gradebook.main_gradebook`).
``similarity SESSION SUBMISSIONS --out FILE``
    Rank pairs of submissions by the similarity of their code (:mod:`grader.similarity`).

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


def usage_error(message: str, parser: argparse.ArgumentParser | None = None) -> int:
    """Say ``message`` on standard error (after the usage line, if a parser is given); 2."""
    if parser is not None:
        parser.print_usage(sys.stderr)
    print(f"error: {message}", file=sys.stderr)
    return 2


def find_session(name: str, solutions):
    """The session ``name`` in ``solutions`` (default :func:`_default_solutions`), or ``None``
    after saying why on standard error (the caller exits with status 2)."""
    from grader import authoring

    folder = solutions if solutions is not None else _default_solutions()
    try:
        return authoring.find_session(name, folder)
    except ValueError as exc:
        usage_error(str(exc))
        return None


def _grade_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m grader grade",
                                     description="Grade a folder of submissions of one session.")
    parser.add_argument("session", help="session id (H01) or notebook name (bakery)")
    parser.add_argument("submissions", type=Path,
                        help="a Moodle or Canvas download (zip or folder), or a folder of "
                             "<student>.ipynb files or <student>/<any>.ipynb folders")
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
    parser.add_argument("--roster", type=Path, default=None,
                        help="CSV of the class (id, name, email): who sent nothing gets a row")
    parser.add_argument("--layout", choices=("auto", "moodle", "canvas", "plain"),
                        default="auto", help="layout of the submissions (default: detected)")
    parser.add_argument("--student", action="append", default=None, metavar="ID",
                        help="regrade just this student in place (repeatable); every other "
                             "row is kept")
    parser.add_argument("--gradebook", type=Path, default=None,
                        help="SQLite gradebook of the course to record the grades into")
    parser.add_argument("--secret", type=Path, default=None, metavar="FILE",
                        help="the course secret: grade each student on their own variant "
                             "(sessions with course.variants)")
    late = parser.add_argument_group("late work (given, they replace the session's course.late)")
    late.add_argument("--due", default=None, metavar="TIME",
                      help="due date, ISO 8601 (2026-10-05T23:59:00+02:00)")
    late.add_argument("--late-policy", choices=("none", "penalty", "refuse"), default=None)
    late.add_argument("--penalty-per-day", type=float, default=None, metavar="PERCENT",
                      help="percent of the session's points lost per day late (penalty)")
    late.add_argument("--penalty-cap", type=float, default=None, metavar="PERCENT",
                      help="most percent lost to lateness (default 100)")
    late.add_argument("--deadline", default=None, metavar="TIME",
                      help="hard deadline: later work is refused")
    late.add_argument("--timezone", default=None, metavar="ZONE",
                      help="time zone of times written without offset (Europe/Paris)")
    return parser


def _late_policy(args, session):
    """The late policy: the command line's, when it gives any, replaces the session's
    ``course.late`` as a whole (``ValueError`` if bad)."""
    from grader import late

    given = {"due": args.due, "policy": args.late_policy, "per_day": args.penalty_per_day,
             "cap": args.penalty_cap, "deadline": args.deadline}
    fields = ({k: v for k, v in given.items() if v is not None}
              if any(v is not None for v in given.values()) else dict(session.late or {}))
    if args.timezone is not None:
        fields["timezone"] = args.timezone
    return late.make_policy(fields)


def _lms_details(folder) -> dict:
    """Names and submission times the LMS download told, for the gradebook."""
    from grader import lms

    return {"names": lms.manifest_field(folder, "name"),
            "submitted_at": lms.manifest_field(folder, "submitted")}


def _collected(args, session):
    """The folder to grade: an LMS download is first collected into OUT/submissions."""
    from grader import lms

    source = args.submissions
    if source.is_dir() and args.roster is None and args.layout in ("auto", "plain") \
            and lms.layout_of(source) == "plain":
        return source
    expected = Path(session.path).name if session.path is not None else None
    collection = lms.collect(source, args.out / "submissions", roster=args.roster,
                             layout=args.layout, expected_name=expected)
    counts: dict[str, int] = {}
    for student in collection.students:
        counts[student.status] = counts.get(student.status, 0) + 1
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
    print(f"collected a {collection.layout} download into {args.out / 'submissions'}: "
          f"{summary or 'nobody'}", file=sys.stderr)
    for problem in collection.problems[:20]:
        print(f"  {problem.student or '-'}: {problem.message}", file=sys.stderr)
    return args.out / "submissions"


def main_grade(argv: list[str]) -> int:
    """The ``grade`` command; returns the exit status."""
    from grader import batch, variants

    parser = _grade_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    if args.jobs is not None and args.jobs < 1:
        return usage_error("--jobs must be at least 1", parser)
    if args.jobs is not None and args.scheduler is not None:
        return usage_error("--jobs does not apply with --scheduler (each Dask worker runs as "
                           "many submissions at once as it has threads: start workers with "
                           "--nthreads)", parser)
    if args.timeout <= 0:
        return usage_error("--timeout must be positive")
    session = find_session(args.session, args.solutions)
    if session is None:
        return 2
    if not args.submissions.exists():
        return usage_error(f"submissions {args.submissions} do not exist")
    try:
        policy = _late_policy(args, session)
        secret = None if args.secret is None else variants.read_secret(args.secret)
        folder = _collected(args, session)
    except ValueError as exc:
        return usage_error(str(exc))
    if session.variants and secret is None:
        print(f"warning: {session.session_id} gives each student a variant, but no --secret "
              "was given: every student is graded on the default variant", file=sys.stderr)
    try:
        results = batch.grade_folder(session, folder, args.out, jobs=args.jobs,
                                     cell_timeout=args.timeout, sandbox=args.sandbox,
                                     force=args.force, scheduler=args.scheduler,
                                     students=args.student, late_policy=policy, secret=secret)
    except ValueError as exc:  # a --student that handed nothing in
        return usage_error(str(exc))
    except (batch.GradingError, RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    counts: dict[str, int] = {}
    for row in results:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items())) or "no submissions"
    print(f"graded {len(results)} submission(s) of {session.session_id}: {summary}; "
          f"see {args.out / 'grades.csv'}")
    retried = sum(1 for row in results if row.get("attempts", 1) > 1)
    if retried:
        print(f"note: {retried} submission(s) needed more than one run (a kernel died or ran out "
              "of time; see the attempts column of results/)", file=sys.stderr)
    late_rows = [row for row in results if row.get("late", {}).get("days")]
    if late_rows:
        refused = sum(1 for row in late_rows if row["late"].get("refused"))
        print(f"late: {len(late_rows)} submission(s), {refused} refused (see the penalty column)",
              file=sys.stderr)
    if any(row.get("late", {}).get("source") == "file" for row in results):
        print("warning: some submission times are file times (no LMS manifest): a copy or an "
              "unzip may have changed them", file=sys.stderr)
    if args.gradebook is not None:
        import sqlite3

        from grader import gradebook, report

        try:
            summary = gradebook.record_into(args.gradebook, session, results,
                                            **_lms_details(folder), roster=args.roster)
            with gradebook.Gradebook.open(args.gradebook) as book:
                report.write_reports(session, book.with_manual_points(session.session_id,
                                                                      results), args.out)
        except (gradebook.GradebookError, sqlite3.Error, OSError) as exc:
            print(f"error: could not record into {args.gradebook} ({exc}); the results are "
                  f"saved: run `python -m grader gradebook {args.gradebook} record {args.out} "
                  f"{session.path}`", file=sys.stderr)
            return 1
        print(f"gradebook {args.gradebook}: {len(summary.inserted)} new, "
              f"{len(summary.updated)} updated, {len(summary.unchanged)} unchanged, "
              f"{len(summary.skipped)} skipped")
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
    commands = ("assign", "grade", "gradebook", "questions", "review", "similarity", "variants")
    if not argv or argv[0] not in commands:
        print("usage: python -m grader {assign,grade,gradebook,similarity} ...\n"
              "  assign SOURCE [--check]   write or check the student notebook\n"
              "  grade SESSION SUBMISSIONS --out OUT [--jobs N | --scheduler ADDRESS]\n"
              "        [--timeout S] [--force] [--sandbox auto|bwrap|none] [--solutions DIR]\n"
              "        [--roster CSV] [--layout auto|moodle|canvas|plain] [--student ID]...\n"
              "        [--gradebook DB]\n"
              "        [--due TIME] [--late-policy none|penalty|refuse] [--penalty-per-day P]\n"
              "        [--penalty-cap P] [--deadline TIME] [--timezone ZONE] [--secret FILE]\n"
              "  gradebook DB {record|show|set|unset|weights|policy|roster|history|export} ...\n"
              "  questions SOURCE... [--markdown FILE] [--check]   the table of the questions\n"
              "  review {sheet OUT SOURCE | import CSV... --gradebook DB --who NAME}\n"
              "  similarity SESSION SUBMISSIONS --out FILE [--top N]\n"
              "  variants {secret --out FILE | codes ROSTER --secret FILE --out CSV | show SOURCE}",
              file=sys.stderr)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    command, rest = argv[0], argv[1:]
    if command == "assign":
        from grader.assign import main_assign

        return main_assign(rest)
    if command == "gradebook":
        from grader.gradebook import main_gradebook

        return main_gradebook(rest)
    if command == "questions":
        from grader.question_table import main_questions

        return main_questions(rest)
    if command == "review":
        from grader.review import main_review

        return main_review(rest)
    if command == "variants":
        from grader.variants import main_variants

        return main_variants(rest)
    if command == "similarity":
        from grader.similarity import main_similarity

        return main_similarity(rest)
    return main_grade(rest)
