"""Review sheets of the questions graded by hand, and the import of their scores.

A question of kind ``"manual"`` (a markdown or code cell the student answers in free text
or with a figure) gets 0 automatic points: a person scores it. The workflow:

1. **grade**: ``python -m grader grade ...`` writes ``OUT/results/*.json``; each row holds
   the student's answer to every manual question under ``"answers"``.
2. **review**: :func:`grader.review_sheet.write_review_sheets` (also ``python -m grader review sheet OUT
   SESSION_SOURCE``) writes, for each manual question ``<qid>``,

   - ``OUT/review/<qid>.html``: the rubric, then every student's answer (text escaped,
     figures inline), each with a score box and a comment box, and a button that downloads
     the filled scores as a CSV file. The page is self-contained (no external resource, no
     server) and works opened from disk;
   - ``OUT/review/<qid>.csv``: the same scores as a template to fill in a spreadsheet
     instead. Rewriting the sheets keeps what was already filled in this file (see
     :func:`write_review_sheets`).

3. **import**: ``python -m grader review import CSV [CSV ...] --gradebook DB --who NAME``
   (:func:`import_scores`) checks every file, then gives each scored row to
   :meth:`grader.gradebook.Gradebook.set_manual`.
4. **gradebook**: the scores are manual points (``overrides``) of the course's gradebook.
   They survive every later grading run, ``--force`` regrades included, because recording a
   batch (:meth:`grader.gradebook.Gradebook.record_batch`) only updates the automatic
   results and never touches the overrides. Re-importing a file changes nothing.

The CSV format (one file per question, self-describing)::

    session,question,student,name,points,max,comment
    H01,q7,alice,Alice Martin,2.5,3,clear argument; the figure lacks units
    H01,q7,bob,Bob Stone,,3,

An empty ``points`` cell means "not scored yet" (the row is skipped on import). ``name``
is only for the reader; ``max`` is the question's points. A text cell that a spreadsheet
would read as a formula (starting with ``= + - @``, a tab or a carriage return), or that
starts with ``'``, is written with one more ``'`` in front, which :func:`read_scores`
removes. The reader accepts a UTF-8 byte-order mark, CRLF line ends, quoted cells, a
``;`` or tab separator and a decimal comma, as spreadsheets write them.

The sheets themselves are written by :mod:`grader.review_sheet`. CSV cells go through
:func:`grader.report.csv_cell`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import re
import sys
from collections.abc import Iterable
from pathlib import Path

from grader.gradebook import MAX_ID
from grader.report import MAX_MESSAGE, csv_cell, format_points
from grader.text import MAX_TEXT, clean_text

#: The columns of a scores file, in order.
COLUMNS = ("session", "question", "student", "name", "points", "max", "comment")
#: Largest scores file read (bytes).
MAX_CSV_BYTES = 20_000_000
#: Problems listed in one error message.
MAX_PROBLEMS = 20

_NUMBER = re.compile(r"[+-]?(?:\d+(?:[.,]\d*)?|[.,]\d+)(?:[eE][+-]?\d+)?")
_FORMULA = ("=", "+", "-", "@", "\t", "\r")

@dataclasses.dataclass(frozen=True)
class Score:
    """One row of a scores file (see :data:`COLUMNS`).

    Attributes
    ----------
    session, question, student : str
        Cleaned ids (as the gradebook stores them).
    points : float or None
        None when the row is not scored yet (empty cell).
    comment : str
        The reviewer's comment (cleaned; "" when empty).
    where : str
        ``"<file>: line <n>"``, for messages (not compared).
    """

    session: str
    question: str
    student: str
    points: float | None
    comment: str
    where: str = dataclasses.field(default="", compare=False)


@dataclasses.dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_scores` did.

    Attributes
    ----------
    applied : int
        Scored rows that changed the gradebook.
    unchanged : int
        Scored rows the gradebook already held (same manual points), or that repeat the
        same score of another file.
    skipped_empty : int
        Rows without points (not scored yet), left alone.
    """

    applied: int
    unchanged: int
    skipped_empty: int


# --------------------------------------------------------------------------- helpers

def manual_questions(session) -> list:
    """The questions of ``session`` graded by hand (``kind == "manual"``), in notebook order."""
    return [q for q in session.questions if getattr(q, "kind", None) == "manual"]


def clean_id(value) -> str:
    """An id as the gradebook stores it (cleaned, at most ``MAX_ID`` characters, stripped)."""
    return clean_text(value, MAX_ID).strip()


def text_cell(text) -> str:
    """A CSV text cell: :func:`grader.report.csv_cell`, and one ``'`` more before a leading ``'``
    (so that :func:`cell_text` removing one ``'`` gives every text back)."""
    cleaned = clean_text("" if text is None else text, MAX_MESSAGE)
    return "'" + cleaned if cleaned.startswith("'") else csv_cell(cleaned)


def cell_text(text: str) -> str:
    """The text of a cell written by :func:`text_cell` (or typed in a spreadsheet)."""
    return text[1:] if text.startswith("'") else text




def read_table(path) -> list[tuple[int, list[str]]]:
    """The records of a CSV file as ``(first line number, cells)``, blank records left out.

    Accepts a UTF-8 BOM, CRLF line ends, quotes, and a ``;`` or tab separator (detected on
    the header line). Raises ``ValueError`` naming the file for a file that cannot be read.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CSV_BYTES:
            raise ValueError(f"{path}: too large ({size:,} bytes; at most {MAX_CSV_BYTES:,})")
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}); save it as "
                         "\"CSV UTF-8\"") from None
    first = text.split("\n", 1)[0]
    delimiter = "," if "," in first else (";" if ";" in first else ("\t" if "\t" in first else ","))
    reader = csv.reader(io.StringIO(text, newline=""), delimiter=delimiter, strict=True)
    records = []
    while True:
        start = reader.line_num + 1
        try:
            cells = next(reader)
        except StopIteration:
            break
        except csv.Error as exc:
            raise ValueError(f"{path}: line {start}: not valid CSV ({exc})") from None
        if any(c.strip() for c in cells):
            records.append((start, cells))
    return records


def column_indices(path, records) -> dict[str, int]:
    """Column positions from the header record (``ValueError`` for missing columns)."""
    if not records:
        raise ValueError(f"{path}: line 1: empty file (the header must be {','.join(COLUMNS)})")
    line, cells = records[0]
    names = [cell_text(c.strip()).lower() for c in cells]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise ValueError(f"{path}: line {line}: missing columns: {', '.join(missing)} "
                         f"(the header must be {','.join(COLUMNS)})")
    twice = sorted({c for c in COLUMNS if names.count(c) > 1})
    if twice:
        raise ValueError(f"{path}: line {line}: repeated columns: {', '.join(twice)}")
    return {name: names.index(name) for name in COLUMNS}


def read_number(text: str) -> float | None:
    """A finite number written in a cell (decimal point or comma), or None."""
    text = text.strip()
    if not _NUMBER.fullmatch(text):
        return None
    return float(text.replace(",", "."))


def _check_session(session) -> tuple[str | None, dict | None]:
    """``(session id, {qid: question} or None)`` of ``read_scores``' ``session`` argument."""
    if session is None:
        return None, None
    if isinstance(session, str):
        return clean_id(session), None
    return clean_id(session.session_id), {q.id: q for q in session.questions}


def read_scores(path, session=None) -> list[Score]:
    """Read and check a scores file (see :data:`COLUMNS` and the module docstring).

    Parameters
    ----------
    path : path-like
        A file written by :func:`write_review_sheets` or downloaded from a review page,
        possibly edited in a spreadsheet.
    session : grader.authoring.Session or str, optional
        When a session is given, every row must be of that session and of one of its
        manual questions, and ``max`` must be the question's points; a session id only
        checks the ``session`` column.

    Returns
    -------
    list of Score
        In file order, the rows without points included (``points`` None).

    Raises
    ------
    ValueError
        Naming the file, the line and the problem of every invalid row (up to
        :data:`MAX_PROBLEMS` of them): missing columns, a missing id, another session, a
        question unknown to the session or not graded by hand, ``max`` not the question's
        points, points not a number, negative or above ``max``, a student twice for one
        question, more cells than the header.
    """
    name = Path(path)
    records = read_table(path)
    column = column_indices(name, records)
    sid, questions = _check_session(session)
    scores, problems, seen = [], [], {}
    for line, cells in records[1:]:
        where = f"{name}: line {line}"
        if len(cells) > len(records[0][1]):
            problems.append(f"{where}: {len(cells)} cells, more than the {len(records[0][1])} "
                            "columns of the header (a comma in a cell without quotes?)")
            continue

        def get(col: str, cells=cells) -> str:
            index = column[col]
            return cell_text(cells[index].strip()) if index < len(cells) else ""

        row_session, question, student = (clean_id(get(c)) for c in ("session", "question", "student"))
        empty = [c for c, v in (("session", row_session), ("question", question),
                                ("student", student)) if not v]
        if empty:
            problems.append(f"{where}: no {' and no '.join(empty)}")
            continue
        if sid is not None and row_session != sid:
            problems.append(f"{where}: session {row_session!r}, not {sid}")
            continue
        limit = read_number(get("max")) if get("max") else None
        if get("max") and (limit is None or limit < 0):
            problems.append(f"{where}: max {clean_text(get('max'), 40)!r} is not a number >= 0")
            continue
        if questions is not None:
            known = questions.get(question)
            if known is None:
                ids = ", ".join(q.id for q in questions.values() if q.kind == "manual")
                problems.append(f"{where}: session {sid} has no question {question!r} "
                                f"(its questions graded by hand: {ids or 'none'})")
                continue
            if known.kind != "manual":
                problems.append(f"{where}: question {question} is not graded by hand "
                                f"(its kind is {clean_text(known.kind, 40)!r})")
                continue
            points_of_question = float(known.points)
            if limit is not None and limit != points_of_question:
                problems.append(f"{where}: max is {format_points(limit)}, but question "
                                f"{question} has {format_points(points_of_question)} points "
                                "(a sheet of an older version of the session?)")
                continue
            limit = points_of_question
        text = get("points")
        points = None
        if text:
            points = read_number(text)
            if points is None:
                problems.append(f"{where}: points {clean_text(text, 40)!r} is not a number")
                continue
            if points < 0:
                problems.append(f"{where}: points {format_points(points)} is negative")
                continue
            if limit is not None and points > limit:
                problems.append(f"{where}: points {format_points(points)} is above the "
                                f"maximum {format_points(limit)}")
                continue
        key = (row_session, question, student)
        if key in seen:
            problems.append(f"{where}: student {student!r} appears twice for {row_session} "
                            f"{question} (lines {seen[key]} and {line})")
            continue
        seen[key] = line
        scores.append(Score(row_session, question, student, points,
                            clean_text(get("comment"), MAX_TEXT).strip(), where))
    if problems:
        raise ValueError(_problems(problems))
    return scores


def _problems(problems: list[str]) -> str:
    shown = problems[:MAX_PROBLEMS]
    if len(problems) > MAX_PROBLEMS:
        shown.append(f"... and {len(problems) - MAX_PROBLEMS} more problem(s)")
    return "\n".join(shown)


def import_scores(db_path, csv_paths: Iterable, *, who: str, session=None) -> ImportSummary:
    """Give the scored rows of scores files to the gradebook as manual points.

    All or nothing: every file is read and checked (:func:`read_scores`), then every scored
    row is checked against the gradebook (known student, session and question, points
    within the question's points there) before anything is changed; any problem raises and
    nothing is applied. Then each scored row is applied with
    :meth:`grader.gradebook.Gradebook.set_manual` (``why`` is the row's comment, or
    ``"review sheet <file name>"``). Importing the same files again changes nothing.

    Parameters
    ----------
    db_path : path-like
        The course's gradebook (must exist, with the batch recorded).
    csv_paths : iterable of path-like
    who : str
        Who scored (kept in the gradebook's audit table).
    session : grader.authoring.Session or str, optional
        Passed to :func:`read_scores`.

    Returns
    -------
    ImportSummary

    Raises
    ------
    ValueError
        Naming the file, line and problem of every invalid row; nothing is applied.
    grader.gradebook.GradebookError
        When the gradebook cannot be used.

    Notes
    -----
    The rows are applied in one transaction by
    :meth:`~grader.gradebook.Gradebook.set_manual_many`, after everything was checked.
    """
    from grader.gradebook import Gradebook

    who = clean_text(who, MAX_ID).strip()
    if not who:
        raise ValueError("an import needs who scored (--who)")
    paths = [Path(p) for p in csv_paths]
    if not paths:
        raise ValueError("no scores file given")
    scores, problems = [], []
    for path in paths:
        try:
            scores += [(path, s) for s in read_scores(path, session)]
        except ValueError as exc:
            problems.append(str(exc))
    if problems:
        raise ValueError("\n".join(problems) + "\nnothing was imported")
    scored, empty, repeated, first = [], 0, 0, {}
    for path, score in scores:
        if score.points is None:
            empty += 1
            continue
        key = (score.session, score.question, score.student)
        if key not in first:
            first[key] = score
            scored.append((path, score))
        elif (first[key].points, first[key].comment) != (score.points, score.comment):
            problems.append(f"{score.where}: student {score.student!r} has another score for "
                            f"{score.session} {score.question} in {first[key].where}")
        else:  # the same score in two files (a template and a page download, say)
            repeated += 1
    with Gradebook.open(db_path) as book:
        students = {s.student_id for s in book.students()}
        sessions = {info.session_id: dict(info.questions) for info in book.sessions()}
        for _, score in scored:
            questions = sessions.get(score.session)
            if score.student not in students:
                problems.append(f"{score.where}: student {score.student!r} is not in the "
                                "gradebook (record the batch first)")
            elif questions is None:
                problems.append(f"{score.where}: session {score.session!r} is not in the "
                                "gradebook (record the batch first)")
            elif score.question not in questions:
                problems.append(f"{score.where}: the gradebook has no question "
                                f"{score.question!r} in session {score.session}")
            elif score.points > questions[score.question]:
                problems.append(f"{score.where}: points {format_points(score.points)} is above "
                                f"the {format_points(questions[score.question])} points of "
                                f"{score.session} {score.question} in the gradebook")
        if problems:
            raise ValueError(_problems(problems) + "\nnothing was imported")
        entries = [(score.student, score.session, score.question, score.points,
                    score.comment or f"review sheet {path.name}") for path, score in scored]
        applied = book.set_manual_many(entries, who=who)  # one transaction for the whole import
    return ImportSummary(applied, len(entries) - applied + repeated, empty)


# --------------------------------------------------------------------------- command line

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m grader review",
                                     description="Review sheets of the questions graded by hand.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sheet = commands.add_parser("sheet", help="write OUT/review/<qid>.html and .csv")
    sheet.add_argument("out_dir", type=Path, help="output folder of a batch (--out of grade)")
    sheet.add_argument("session_source", type=Path, help="the session's source notebook")
    sheet.add_argument("--roster", type=Path, default=None,
                       help="class CSV (id, name, email) for the students' names")
    imports = commands.add_parser("import", help="import filled scores into the gradebook")
    imports.add_argument("csv", nargs="+", type=Path, help="scores files (review/<qid>.csv "
                                                           "or downloaded from a review page)")
    imports.add_argument("--gradebook", type=Path, required=True, help="the course's gradebook")
    imports.add_argument("--who", required=True, help="who scored (kept in the audit table)")
    imports.add_argument("--session", default=None,
                         help="check the rows against this session (source notebook or id)")
    return parser


def names_of(out_dir, roster=None) -> dict[str, str]:
    """Display names from the LMS manifest of ``OUT/submissions`` and the roster, if any."""
    from grader import lms
    from grader.gradebook import read_roster

    names = lms.manifest_field(Path(out_dir) / "submissions", "name")
    if roster is not None:
        names.update({row["id"]: row["name"] for row in read_roster(roster) if row["name"]})
    return names


def _sheet(args) -> int:
    from grader import authoring
    from grader.cli import usage_error
    from grader.gradebook import read_results
    from grader.review_sheet import write_review_sheets

    try:
        session = authoring.load_session(args.session_source)
        rows, warnings = read_results(args.out_dir)
        names = names_of(args.out_dir, args.roster)
    except (ValueError, FileNotFoundError) as exc:
        return usage_error(clean_text(exc))
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    if not manual_questions(session):
        return usage_error(f"session {clean_text(session.session_id)} has no question graded "
                           "by hand (kind manual)")
    problems: list[str] = []
    try:
        written = write_review_sheets(session, rows, args.out_dir, names, problems=problems)
    except OSError as exc:
        print(f"error: {clean_text(exc)}", file=sys.stderr)
        return 1
    for problem in problems:
        print(f"warning: {clean_text(problem)}", file=sys.stderr)
    for path in written:
        print(f"wrote {path}")
    return 0


def _import(args) -> int:
    import sqlite3

    from grader.cli import usage_error
    from grader.gradebook import GradebookError

    if not args.gradebook.is_file():
        return usage_error(f"no gradebook {args.gradebook} (record the batch into it first)")
    absent = [str(p) for p in args.csv if not p.is_file()]
    if absent:
        return usage_error(f"no such scores file: {', '.join(absent)}")
    session = args.session
    if session is not None and (session.endswith(".ipynb") or Path(session).exists()):
        from grader import authoring

        try:
            session = authoring.load_session(session)
        except ValueError as exc:
            return usage_error(clean_text(exc))
    try:
        summary = import_scores(args.gradebook, args.csv, who=args.who, session=session)
    except ValueError as exc:
        for line in str(exc).splitlines():
            print(f"error: {clean_text(line)}", file=sys.stderr)
        return 1
    except (GradebookError, sqlite3.Error, OSError) as exc:
        print(f"error: {clean_text(exc)}", file=sys.stderr)
        return 1
    print(f"imported into {args.gradebook}: {summary.applied} changed, {summary.unchanged} "
          f"unchanged, {summary.skipped_empty} not scored yet (empty points)")
    return 0


def main_review(argv: list[str]) -> int:
    """The ``review`` command; returns the exit status.

    ``python -m grader review sheet OUT SESSION_SOURCE [--roster CSV]`` rewrites the review
    sheets from ``OUT/results/*.json``; ``python -m grader review import CSV [CSV ...]
    --gradebook DB --who NAME [--session S]`` imports filled scores.

    Returns
    -------
    int
        0 on success; 2 for usage errors (bad arguments, missing files or folders, an
        unreadable session, a session without manual questions); 1 when an import fails
        (an invalid row: nothing is imported; an unusable gradebook) or a sheet cannot be
        written.
    """
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    return _sheet(args) if args.command == "sheet" else _import(args)
