"""The ``gradebook`` command of :mod:`grader.gradebook` (``python -m grader gradebook DB ...``).

The commands are listed in the docstring of :mod:`grader.gradebook`; :func:`main_gradebook`
is also importable from there.
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
from pathlib import Path

from grader.gradebook import (MISSING_POLICIES, Gradebook, GradebookError, read_results,
                              read_roster)
from grader.text import clean_text


def _fmt(value) -> str:
    from grader.report import format_points

    return "-" if value is None else format_points(value)


def _pairs(items: list[str], what: str) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ValueError(f"{what} must be given as SESSION=VALUE, got {clean_text(item, 80)!r}")
        out[key.strip()] = value.strip()
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m grader gradebook",
                                     description="A course's gradebook across sessions.")
    parser.add_argument("db", type=Path, help="the course's gradebook (SQLite file)")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    record = commands.add_parser("record", help="record a batch's results/*.json")
    record.add_argument("out_dir", type=Path, help="output folder of a batch (--out of grade)")
    record.add_argument("session_source",
                        help="the session's source notebook, or its session id")
    record.add_argument("--who", default="grader", help="recorded in the audit table")
    show = commands.add_parser("show", help="print the course table, or one session's")
    show.add_argument("--session", default=None)
    manual = commands.add_parser("set", help="give manual points to one question")
    manual.add_argument("points", type=float)
    unset = commands.add_parser("unset", help="remove the manual points of one question")
    for sub in (manual, unset):
        sub.add_argument("--student", required=True)
        sub.add_argument("--session", required=True)
        sub.add_argument("--question", required=True)
        sub.add_argument("--who", required=True, help="who makes the change")
        sub.add_argument("--why", required=True, help="why (kept in the audit table)")
    weights = commands.add_parser("weights", help="set course weights: S=W ...")
    weights.add_argument("pairs", nargs="+", metavar="S=W")
    policy = commands.add_parser("policy", help="how a missing session counts in the total")
    policy.add_argument("missing", choices=MISSING_POLICIES)
    roster = commands.add_parser("roster", help="load a roster CSV (columns id, name, email)")
    roster.add_argument("csv", type=Path)
    history = commands.add_parser("history", help="print the audit table")
    history.add_argument("--student", default=None)
    export = commands.add_parser("export", help="write a CSV file an LMS imports")
    export.add_argument("lms", choices=("moodle", "canvas"))
    export.add_argument("--session", default=None, help="one session (default: every session)")
    export.add_argument("--out", type=Path, required=True)
    export.add_argument("--canvas-assignment", action="append", default=[], metavar="S=ID",
                        help="the Canvas assignment id of session S (repeat per session)")
    export.add_argument("--moodle-id", choices=("email", "id"), default="email",
                        help="the column Moodle identifies students by (default email)")
    return parser


def _load_session(source: str):
    """The session of a ``record`` command: a source notebook, or a plain session id."""
    path = Path(source)
    if path.suffix == ".ipynb" or path.exists():
        from grader import authoring

        return authoring.load_session(path)
    return source


def _show(book: Gradebook, session: str | None, out) -> None:
    if session is not None:
        info = book.session(session)
        ids = [q for q, _ in info.questions]
        print("\t".join(["student", "name", *ids, "penalty", "total", "max", "status", "manual"]),
              file=out)
        for row in book.session_table(session):
            print("\t".join([clean_text(row.student), clean_text(row.name),
                             *(_fmt(row.points[q]) for q in ids), _fmt(row.penalty),
                             _fmt(row.total), _fmt(row.max_points), row.status,
                             ",".join(row.manual)]), file=out)
        return
    table = book.course_table()
    print("\t".join(["student", "name", *(s.session_id for s in table.sessions), "total %"]),
          file=out)
    for row in table.rows:
        print("\t".join([clean_text(row.student), clean_text(row.name),
                         *(_fmt(row.points[s.session_id]) for s in table.sessions),
                         _fmt(row.total)]), file=out)
    weights = ", ".join(f"{s.session_id}={s.weight:g}" for s in table.sessions)
    print(f"weights: {weights or 'none'}; missing sessions: {table.missing_policy}", file=out)


def _run(args, book: Gradebook) -> int:
    from grader import exports

    if args.command == "record":
        rows, warnings = read_results(args.out_dir)
        for warning in warnings:
            print(f"warning: {warning}", file=sys.stderr)
        summary = book.record_batch(_load_session(args.session_source), rows, who=args.who)
        for line in summary.skipped:
            print(f"warning: skipped {line}", file=sys.stderr)
        print(f"recorded {summary.session}: {len(summary.inserted)} new, {len(summary.updated)} "
              f"updated, {len(summary.unchanged)} unchanged, {len(summary.skipped)} skipped")
    elif args.command == "show":
        _show(book, args.session, sys.stdout)
    elif args.command in ("set", "unset"):
        if args.command == "set":
            changed = book.set_manual(args.student, args.session, args.question, args.points,
                                      who=args.who, why=args.why)
        else:
            changed = book.clear_manual(args.student, args.session, args.question,
                                        who=args.who, why=args.why)
        print("changed" if changed else "nothing to change")
    elif args.command == "weights":
        book.set_weights(_pairs(args.pairs, "a weight"))
    elif args.command == "policy":
        book.set_policy(args.missing)
    elif args.command == "roster":
        problems: list[str] = []
        rows = read_roster(args.csv, problems)
        for problem in problems:
            print(f"warning: {problem}", file=sys.stderr)
        print(f"{book.set_roster(rows)} student(s) in the roster")
    elif args.command == "history":
        for entry in book.history(args.student):
            target = " ".join(filter(None, [entry.student, entry.session, entry.question]))
            change = f"{_fmt(entry.old_points)} -> {_fmt(entry.new_points)}"
            print("\t".join([entry.at, entry.action, clean_text(entry.who), target, change,
                             clean_text(entry.why), clean_text(entry.detail)]))
    elif args.command == "export":
        if args.lms == "moodle":
            result = exports.moodle_export(book, args.session, identify_by=args.moodle_id)
        else:
            result = exports.canvas_export(book, args.session,
                                           assignment_ids=_pairs(args.canvas_assignment,
                                                                 "a Canvas assignment"))
        result.write(args.out)
        for warning in result.warnings:
            print(f"note: {warning}", file=sys.stderr)
        print(f"wrote {args.out} ({result.rows} student(s))")
    return 0


def main_gradebook(argv: list[str]) -> int:
    """The ``gradebook`` command; returns the exit status.

    0 on success; 2 for usage errors (bad arguments, unknown student, session or
    question, points out of range, missing output folder); 1 when the database cannot be
    used (not a gradebook, made by a newer kit, disk errors).
    """
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    try:
        with Gradebook.open(args.db) as book:
            return _run(args, book)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"error: {clean_text(message)}", file=sys.stderr)
        return 2
    except (GradebookError, sqlite3.Error, OSError) as exc:
        print(f"error: {clean_text(exc)}", file=sys.stderr)
        return 1
