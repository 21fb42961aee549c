"""A course's gradebook: every session's results in one SQLite database, with manual changes.

The grader writes one result file per submission (:mod:`grader.batch`); a course has many
sessions, a roster, manual corrections and a weighting. This module keeps all of that in one
SQLite file per course (``sqlite3`` from the standard library) and computes the course
table from it; :mod:`grader.exports` turns it into the CSV files an LMS imports.

What is stored
--------------
``students(student_id, name, email)``
    The student id is the id the result rows carry (the submission's file name), which
    should be the LMS participant id (see :mod:`grader.exports`); name and email come from
    the roster (:meth:`Gradebook.set_roster`) or from ``names`` when recording.
``sessions(session_id, name, max_points, weight)``
    The weight of a session counts in the course total (default 1).
``questions(session_id, question_id, position, max_points)``
    A session's questions are those of its last recorded batch, in notebook order.
``results(student_id, session_id, status, message, job_key, submitted_at, recorded_at)``
    The automatic grade of each student in each session, as the last recorded batch gave
    it, with its points question by question in
    ``scores(student_id, session_id, question_id, points, max_points, message)``.
    ``job_key`` is the submission's hash (:mod:`grader.batch`), ``submitted_at`` when it
    was handed in (when known) and ``recorded_at`` when this grade was recorded;
    ``penalty`` the points lost to lateness and ``late`` why (:mod:`grader.late`): the
    session's total is ``max(0, sum of the effective points - penalty)``.
``overrides(student_id, session_id, question_id, points, who, why, at)``
    Manual points. An override replaces the automatic points of its question, and nothing
    automatic ever removes it: re-recording a session, even after a ``--force`` regrade,
    updates ``results`` and ``scores`` only. Only :meth:`Gradebook.clear_manual` removes one.
``audit(seq, at, who, why, action, student_id, session_id, question_id, ...)``
    With ``old_points``, ``new_points`` and ``detail``. Append-only (triggers refuse every
    ``UPDATE`` and ``DELETE``): one entry per recorded change of an automatic grade
    (``record``), per manual change (``manual``, ``clear``), per weight or policy change
    (``weight``, ``policy``). Recording unchanged rows adds nothing.
``settings(key, value)``
    The course's ``missing_policy`` (see :meth:`Gradebook.course_table`).

The database's layout version is ``PRAGMA user_version`` (:data:`SCHEMA_VERSION`).
:data:`MIGRATIONS` lists the steps from an empty file to the current layout; opening a
database applies the missing ones in order, each in its own transaction (a database made
by a newer kit is refused, never changed).

Safety: every statement is parameterized (ids, names and messages are plain data, never
SQL), foreign keys are on, every change is one transaction (a crash while recording a
batch leaves the previous state whole), the journal is in WAL mode. Every text that may
come from a student goes through :func:`grader.text.clean_text` before it is stored, so
the database holds no control character, terminal escape or lone surrogate.

Command line (:func:`main_gradebook`)::

    python -m grader gradebook DB record OUT_DIR SESSION_SOURCE [--who W]
    python -m grader gradebook DB show [--session S]
    python -m grader gradebook DB set POINTS --student ID --session S --question Q
                                         --who W --why TEXT
    python -m grader gradebook DB unset --student ID --session S --question Q
                                           --who W --why TEXT
    python -m grader gradebook DB weights S=W ...
    python -m grader gradebook DB policy {exclude,zero}
    python -m grader gradebook DB roster CSV
    python -m grader gradebook DB history [--student ID]
    python -m grader gradebook DB export {moodle|canvas} [--session S] --out FILE
                                         [--canvas-assignment S=ID ...] [--moodle-id {email,id}]
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import json
import math
import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path

from grader.text import MAX_TEXT, clean_text

#: The layout version this module writes (``PRAGMA user_version``).
SCHEMA_VERSION = 4
# MAX_TEXT (from grader.text): longest name, email or message kept (characters).
#: Longest id (student, session, question) kept (characters).
MAX_ID = 200
#: Policies for a session a student has no grade in (see :meth:`Gradebook.course_table`).
MISSING_POLICIES = ("exclude", "zero")

_APPEND_ONLY = "the audit table is append-only"

#: The migrations: ``MIGRATIONS[k]`` takes a database from version ``k`` to ``k + 1``.
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    # 0 -> 1: students, sessions, questions, automatic results and their scores.
    ("""CREATE TABLE students (
            student_id TEXT PRIMARY KEY,
            name TEXT NOT NULL DEFAULT '',
            email TEXT NOT NULL DEFAULT '')""",
     """CREATE TABLE sessions (
            session_id TEXT PRIMARY KEY,
            name TEXT NOT NULL DEFAULT '',
            max_points REAL NOT NULL DEFAULT 0)""",
     """CREATE TABLE questions (
            session_id TEXT NOT NULL REFERENCES sessions(session_id) ON DELETE CASCADE,
            question_id TEXT NOT NULL,
            position INTEGER NOT NULL,
            max_points REAL NOT NULL,
            PRIMARY KEY (session_id, question_id))""",
     """CREATE TABLE results (
            student_id TEXT NOT NULL REFERENCES students(student_id),
            session_id TEXT NOT NULL REFERENCES sessions(session_id),
            status TEXT NOT NULL,
            message TEXT NOT NULL DEFAULT '',
            job_key TEXT NOT NULL DEFAULT '',
            submitted_at TEXT,
            recorded_at TEXT NOT NULL,
            PRIMARY KEY (student_id, session_id))""",
     """CREATE TABLE scores (
            student_id TEXT NOT NULL,
            session_id TEXT NOT NULL,
            question_id TEXT NOT NULL,
            points REAL NOT NULL,
            max_points REAL NOT NULL,
            message TEXT NOT NULL DEFAULT '',
            PRIMARY KEY (student_id, session_id, question_id),
            FOREIGN KEY (student_id, session_id)
                REFERENCES results(student_id, session_id) ON DELETE CASCADE)"""),
    # 1 -> 2: course weights, manual overrides and the append-only audit table.
    ("ALTER TABLE sessions ADD COLUMN weight REAL NOT NULL DEFAULT 1.0",
     """CREATE TABLE overrides (
            student_id TEXT NOT NULL REFERENCES students(student_id),
            session_id TEXT NOT NULL REFERENCES sessions(session_id),
            question_id TEXT NOT NULL,
            points REAL NOT NULL,
            who TEXT NOT NULL,
            why TEXT NOT NULL,
            at TEXT NOT NULL,
            PRIMARY KEY (student_id, session_id, question_id))""",
     """CREATE TABLE audit (
            seq INTEGER PRIMARY KEY AUTOINCREMENT,
            at TEXT NOT NULL,
            who TEXT NOT NULL,
            why TEXT NOT NULL DEFAULT '',
            action TEXT NOT NULL,
            student_id TEXT,
            session_id TEXT,
            question_id TEXT,
            old_points REAL,
            new_points REAL,
            detail TEXT NOT NULL DEFAULT '')""",
     f"""CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit
         BEGIN SELECT RAISE(ABORT, '{_APPEND_ONLY}'); END""",
     f"""CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit
         BEGIN SELECT RAISE(ABORT, '{_APPEND_ONLY}'); END"""),
    # 2 -> 3: course settings (the missing-session policy) and an index for histories.
    ("""CREATE TABLE settings (
            key TEXT PRIMARY KEY,
            value TEXT NOT NULL)""",
     "INSERT INTO settings (key, value) VALUES ('missing_policy', 'exclude')",
     "CREATE INDEX audit_by_student ON audit (student_id, seq)"),
    # 3 -> 4: late work: the points a result loses to lateness, and why.
    ("ALTER TABLE results ADD COLUMN penalty REAL NOT NULL DEFAULT 0",
     "ALTER TABLE results ADD COLUMN late TEXT NOT NULL DEFAULT ''"),
)


class GradebookError(RuntimeError):
    """The database cannot be used (not a gradebook, made by a newer kit, unreadable)."""


# --------------------------------------------------------------------------- plain data

@dataclasses.dataclass(frozen=True)
class Student:
    """A student of the course.

    Attributes
    ----------
    student_id : str
        The id of the result rows: the LMS participant id.
    name, email : str
        Display name and email address ("" when unknown).
    """

    student_id: str
    name: str
    email: str


@dataclasses.dataclass(frozen=True)
class SessionInfo:
    """A session of the course.

    Attributes
    ----------
    session_id, name : str
    max_points : float
        Points of the whole session.
    weight : float
        Weight of the session in the course total.
    questions : tuple of (str, float)
        ``(question id, max points)`` in notebook order.
    """

    session_id: str
    name: str
    max_points: float
    weight: float
    questions: tuple[tuple[str, float], ...]

    @property
    def title(self) -> str:
        """``"<id> <name>"`` (or just the id): how the session is named in exports."""
        return f"{self.session_id} {self.name}".strip()


@dataclasses.dataclass(frozen=True)
class SessionRow:
    """One student's grade in one session (a row of :meth:`Gradebook.session_table`).

    Attributes
    ----------
    student, name, email : str
    status : str
        The recorded status (``"ok"``, ``"timeout"``...), ``"manual"`` when only manual
        points exist, ``"missing"`` when the student has no grade in the session.
    points : dict
        Effective points by question id (manual when overridden); None when missing.
    manual : tuple of str
        The question ids whose points are manual.
    total : float or None
        ``max(0, sum of points - penalty)`` (None when missing).
    max_points : float
    message, job_key : str
    submitted_at, recorded_at : str or None
        ISO 8601 UTC times (``2026-01-31T12:00:00Z``).
    penalty : float
        Points lost to lateness (:mod:`grader.late`).
    late : str
        Why ("" when on time or without a due date).
    comments : dict
        The comment (``why``) of each manual score, by question id.
    """

    student: str
    name: str
    email: str
    status: str
    points: dict
    manual: tuple[str, ...]
    total: float | None
    max_points: float
    message: str
    job_key: str
    submitted_at: str | None
    recorded_at: str | None
    penalty: float = 0.0
    late: str = ""
    comments: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class CourseRow:
    """One student's line of the course table.

    Attributes
    ----------
    student, name, email : str
    points : dict
        Effective points by session id; None for a session the student has no grade in.
    total : float or None
        Weighted course total in percent (see :meth:`Gradebook.course_table`).
    missing : tuple of str
        Ids of the sessions without a grade.
    """

    student: str
    name: str
    email: str
    points: dict
    total: float | None
    missing: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class CourseTable:
    """The course table: its sessions (the columns), one row per student, the policy."""

    sessions: tuple[SessionInfo, ...]
    rows: tuple[CourseRow, ...]
    missing_policy: str


@dataclasses.dataclass(frozen=True)
class AuditEntry:
    """One entry of the audit table (see the module docstring)."""

    seq: int
    at: str
    who: str
    why: str
    action: str
    student: str | None
    session: str | None
    question: str | None
    old_points: float | None
    new_points: float | None
    detail: str


@dataclasses.dataclass(frozen=True)
class RecordSummary:
    """What :meth:`Gradebook.record_batch` did.

    Attributes
    ----------
    session : str
    inserted, updated, unchanged : tuple of str
        Student ids whose grade is new, changed, or was already recorded as is.
    skipped : tuple of str
        One line per row left out, saying why (the previous record, if any, is kept).
    """

    session: str
    inserted: tuple[str, ...]
    updated: tuple[str, ...]
    unchanged: tuple[str, ...]
    skipped: tuple[str, ...]


# --------------------------------------------------------------------------- helpers

def _ident(value, what: str) -> str:
    """An id as stored: cleaned text, not empty (``ValueError`` otherwise)."""
    if not isinstance(value, (str, int)) or isinstance(value, bool):
        raise ValueError(f"the {what} id must be text, got {type(value).__name__}")
    text = clean_text(value, MAX_ID).strip()
    if not text:
        raise ValueError(f"the {what} id is empty")
    return text


def _text(value, limit: int = MAX_TEXT) -> str:
    return "" if value is None else clean_text(value, limit)


def _number(value) -> float | None:
    """``value`` as a finite float, or None."""
    if isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def _iso(when) -> str:
    """``when`` (a datetime, an ISO 8601 text, None for now) as ``YYYY-MM-DDTHH:MM:SSZ``."""
    if when is None:
        moment = _dt.datetime.now(_dt.timezone.utc)
    elif isinstance(when, _dt.datetime):
        moment = when
    elif isinstance(when, str):
        try:
            moment = _dt.datetime.fromisoformat(when.strip())
        except ValueError:
            raise ValueError(f"not an ISO 8601 time: {clean_text(when, 80)!r}") from None
    else:
        raise ValueError(f"a time must be a datetime or ISO 8601 text, got {type(when).__name__}")
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=_dt.timezone.utc)
    return moment.astimezone(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@contextlib.contextmanager
def _transaction(db: sqlite3.Connection):
    """One write transaction of a connection in autocommit mode: committed at the end of the
    block, rolled back on any error."""
    db.execute("BEGIN IMMEDIATE")
    try:
        yield db
    except BaseException:
        db.execute("ROLLBACK")
        raise
    db.execute("COMMIT")


def _session_parts(session) -> tuple[str, str | None, float | None, list | None]:
    """``(id, name, max points, [(qid, max)])`` of a session id or an authoring Session."""
    if isinstance(session, str):
        return _ident(session, "session"), None, None, None
    sid = _ident(getattr(session, "session_id", None), "session")
    questions = [(_ident(q.id, "question"), float(q.points)) for q in session.questions]
    return sid, _text(getattr(session, "name", ""), MAX_ID), float(session.max_points), questions


# --------------------------------------------------------------------------- the gradebook

class Gradebook:
    """A course's gradebook in a SQLite file; open it with :meth:`open` (a context manager).

    Parameters
    ----------
    connection : sqlite3.Connection
        An open connection in autocommit mode, already migrated (use :meth:`open`).
    """

    def __init__(self, connection: sqlite3.Connection):
        self._db = connection

    # ----------------------------------------------------------------- opening

    @classmethod
    @contextlib.contextmanager
    def open(cls, path):
        """Open (creating or migrating it if needed) the gradebook at ``path``.

        Parameters
        ----------
        path : path-like
            The database file (created with its folder when missing).

        Yields
        ------
        Gradebook
            Closed when the ``with`` block ends.

        Raises
        ------
        GradebookError
            If the file is not a SQLite database, or was made by a newer version of the
            kit (its ``user_version`` exceeds :data:`SCHEMA_VERSION`).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            connection = sqlite3.connect(str(path), isolation_level=None, timeout=30)
        except sqlite3.Error as exc:
            raise GradebookError(f"cannot open the gradebook {path}: {exc}") from None
        try:
            try:
                connection.execute("PRAGMA foreign_keys = ON")
                connection.execute("PRAGMA busy_timeout = 30000")
                connection.execute("PRAGMA journal_mode = WAL")
                migrate(connection)
            except sqlite3.DatabaseError as exc:
                raise GradebookError(f"{path} is not a usable gradebook ({exc})") from None
            yield cls(connection)
        finally:
            connection.close()

    def _transaction(self):
        """One write transaction (see :func:`_transaction`)."""
        return _transaction(self._db)

    def _audit(self, db, *, at: str, who: str, action: str, why: str = "", student=None,
               session=None, question=None, old=None, new=None, detail: str = "") -> None:
        db.execute("INSERT INTO audit (at, who, why, action, student_id, session_id, question_id,"
                   " old_points, new_points, detail) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                   (at, who, why, action, student, session, question, old, new, detail))

    # ----------------------------------------------------------------- roster and settings

    def set_roster(self, rows: Iterable[Mapping]) -> int:
        """Add or update students from roster rows; return how many rows were applied.

        Parameters
        ----------
        rows : iterable of mapping
            Each with the student id under ``"id"`` (or ``"student"``), and optionally
            ``"name"`` and ``"email"``. The roster is the authority on names and emails:
            a given name or email replaces the stored one. Students not listed are kept.

        Raises
        ------
        ValueError
            For a row without a usable id (nothing is changed then).
        """
        entries = []
        for number, row in enumerate(rows, 1):
            if not isinstance(row, Mapping):
                raise ValueError(f"roster row {number} is not a mapping")
            raw = row.get("id", row.get("student"))
            try:
                sid = _ident(raw, "student")
            except ValueError as exc:
                raise ValueError(f"roster row {number}: {exc}") from None
            entries.append((sid, row.get("name"), row.get("email")))
        with self._transaction() as db:
            for sid, name, email in entries:
                db.execute("INSERT INTO students (student_id) VALUES (?) ON CONFLICT DO NOTHING",
                           (sid,))
                if name is not None:
                    db.execute("UPDATE students SET name = ? WHERE student_id = ?",
                               (_text(name, MAX_ID), sid))
                if email is not None:
                    db.execute("UPDATE students SET email = ? WHERE student_id = ?",
                               (_text(email, MAX_ID).strip(), sid))
        return len(entries)

    def set_weights(self, weights: Mapping[str, float], *, who: str = "instructor",
                    when=None) -> None:
        """Set the course weight of sessions (a session not recorded yet is created).

        Parameters
        ----------
        weights : mapping
            ``{session id: weight}``; a weight is a finite number >= 0 (0 leaves the
            session out of the course total).
        who : str
            Recorded in the audit table.
        when : datetime or str, optional
            Time of the change (default now).

        Raises
        ------
        ValueError
            For a bad id or weight (nothing is changed then).
        """
        checked = []
        for key, value in weights.items():
            weight = _number(value)
            if weight is None or weight < 0:
                raise ValueError(f"the weight of {clean_text(key, 80)!r} must be a finite "
                                 f"number >= 0, got {clean_text(value, 80)!r}")
            checked.append((_ident(key, "session"), weight))
        at, who = _iso(when), _text(who, MAX_ID)
        with self._transaction() as db:
            for sid, weight in checked:
                db.execute("INSERT INTO sessions (session_id) VALUES (?) ON CONFLICT DO NOTHING",
                           (sid,))
                old = db.execute("SELECT weight FROM sessions WHERE session_id = ?",
                                 (sid,)).fetchone()[0]
                if old != weight:
                    db.execute("UPDATE sessions SET weight = ? WHERE session_id = ?", (weight, sid))
                    self._audit(db, at=at, who=who, action="weight", session=sid, old=old,
                                new=weight)

    def set_policy(self, missing: str, *, who: str = "instructor", when=None) -> None:
        """Set how a session without a grade counts in the course total.

        Parameters
        ----------
        missing : {"exclude", "zero"}
            ``"exclude"``: the total is the weighted mean over the sessions the student
            has a grade in; ``"zero"``: a missing session counts 0.
        """
        if missing not in MISSING_POLICIES:
            raise ValueError(f"the missing policy must be one of {', '.join(MISSING_POLICIES)}")
        with self._transaction() as db:
            old = self._policy(db)
            if old != missing:
                db.execute("UPDATE settings SET value = ? WHERE key = 'missing_policy'", (missing,))
                self._audit(db, at=_iso(when), who=_text(who, MAX_ID), action="policy",
                            detail=f"missing sessions: {old} -> {missing}")

    @staticmethod
    def _policy(db) -> str:
        row = db.execute("SELECT value FROM settings WHERE key = 'missing_policy'").fetchone()
        return row[0] if row and row[0] in MISSING_POLICIES else "exclude"

    # ----------------------------------------------------------------- recording

    def record_batch(self, session, rows: Iterable, *, submitted_at=None,
                     names: Mapping[str, str] | None = None, who: str = "grader",
                     when=None) -> RecordSummary:
        """Record the result rows of one batch (``OUT/results/*.json``) of one session.

        Idempotent: recording the same rows again changes nothing (not even the audit
        table); a row whose status, message, job key or scores differ from the record
        replaces it. Manual points (:meth:`set_manual`) are never touched. The whole
        batch is one transaction.

        Parameters
        ----------
        session : str or grader.authoring.Session
            The session id, or the session itself (its name, points and questions are
            then recorded too; otherwise they come from the rows).
        rows : iterable of dict
            Result rows (``grader.batch.ROW_KEYS``). A row that is not a dict, has no
            student, belongs to another session or is transient (``"transient": true``
            or status ``"transient"``: not a grade) is skipped, keeping what was recorded.
        submitted_at : datetime or str or mapping, optional
            When the submissions were handed in: one time for all, or ``{student: time}``.
            Unknown times keep the recorded one.
        names : mapping, optional
            ``{student: display name}`` for students recorded without a name.
        who : str
            Recorded in the audit table for changed grades.
        when : datetime or str, optional
            The recording time (default now).

        Returns
        -------
        RecordSummary
        """
        sid, name, max_points, questions = _session_parts(session)
        rows = list(rows)
        names = dict(names or {})
        at, who = _iso(when), _text(who, MAX_ID)
        parsed, skipped = [], []
        for number, row in enumerate(rows, 1):
            try:
                parsed.append(self._parse_row(sid, row, submitted_at))
            except ValueError as exc:
                skipped.append(f"row {number}: {exc}")
        if questions is None:
            seen: dict[str, float] = {}
            for item in parsed:
                for qid, (_, qmax, _) in item["scores"].items():
                    seen.setdefault(qid, qmax)
            questions = list(seen.items()) or None
        if max_points is None:
            first = next((p["max"] for p in parsed if p["max"] is not None), None)
            max_points = first if first is not None else (
                sum(m for _, m in questions) if questions else None)
        inserted, updated, unchanged = [], [], []
        with self._transaction() as db:
            self._write_session(db, sid, name, max_points, questions)
            for item in parsed:
                outcome = self._write_result(db, sid, item, names, at, who)
                {"inserted": inserted, "updated": updated, "unchanged": unchanged}[outcome].append(
                    item["student"])
        return RecordSummary(sid, tuple(inserted), tuple(updated), tuple(unchanged), tuple(skipped))

    @staticmethod
    def _parse_row(sid: str, row, submitted_at) -> dict:
        """A result row checked and cleaned (``ValueError`` saying why it is skipped)."""
        if not isinstance(row, dict):
            raise ValueError("not a result row")
        student = _ident(row.get("student"), "student")
        if row.get("session") is not None and _text(row.get("session"), MAX_ID) != sid:
            raise ValueError(f"{student}: the row is of session "
                             f"{_text(row.get('session'), 80)!r}, not {sid}")
        status = _text(row.get("status"), 40) or "unknown"
        if row.get("transient") or status == "transient":
            raise ValueError(f"{student}: not graded yet (transient); the record is kept")
        questions = row.get("questions")
        if not isinstance(questions, dict):
            raise ValueError(f"{student}: the row has no questions")
        scores = {}
        for qid, item in questions.items():
            item = item if isinstance(item, dict) else {}
            qmax = _number(item.get("max"))
            scores[_ident(qid, "question")] = (_number(item.get("points")) or 0.0,
                                               qmax if qmax is not None else 0.0,
                                               _text(item.get("message")))
        when = submitted_at.get(student) if isinstance(submitted_at, Mapping) else submitted_at
        lateness = row.get("late") if isinstance(row.get("late"), dict) else {}
        penalty = _number(row.get("penalty")) or 0.0
        if when is None and lateness.get("submitted"):
            when = lateness["submitted"]
        return {"student": student, "status": status, "message": _text(row.get("message")),
                "job_key": _text(row.get("job_key"), MAX_ID), "scores": scores,
                "max": _number(row.get("max")),
                "submitted_at": None if when is None else _iso(when),
                "penalty": max(0.0, penalty), "late": _text(lateness.get("message", ""))}

    @staticmethod
    def _write_session(db, sid: str, name, max_points, questions) -> None:
        db.execute("INSERT INTO sessions (session_id) VALUES (?) ON CONFLICT DO NOTHING", (sid,))
        if name:
            db.execute("UPDATE sessions SET name = ? WHERE session_id = ?", (name, sid))
        if max_points is not None:
            db.execute("UPDATE sessions SET max_points = ? WHERE session_id = ?",
                       (float(max_points), sid))
        if questions:
            keep = [qid for qid, _ in questions]
            db.execute(f"DELETE FROM questions WHERE session_id = ? AND question_id NOT IN "
                       f"({', '.join('?' * len(keep))})", (sid, *keep))
            for position, (qid, qmax) in enumerate(questions):
                db.execute("INSERT INTO questions (session_id, question_id, position, max_points) "
                           "VALUES (?, ?, ?, ?) ON CONFLICT (session_id, question_id) DO UPDATE "
                           "SET position = excluded.position, max_points = excluded.max_points",
                           (sid, qid, position, qmax))

    def _write_result(self, db, sid: str, item: dict, names: Mapping, at: str, who: str) -> str:
        """Record one parsed row; ``"inserted"``, ``"updated"`` or ``"unchanged"``."""
        student = item["student"]
        db.execute("INSERT INTO students (student_id, name) VALUES (?, ?) ON CONFLICT DO NOTHING",
                   (student, _text(names.get(student, ""), MAX_ID)))
        if names.get(student):
            db.execute("UPDATE students SET name = ? WHERE student_id = ? AND name = ''",
                       (_text(names[student], MAX_ID), student))
        old = db.execute("SELECT status, message, job_key, submitted_at, penalty, late FROM results "
                         "WHERE student_id = ? AND session_id = ?", (student, sid)).fetchone()
        old_scores = {q: (p, m, msg) for q, p, m, msg in db.execute(
            "SELECT question_id, points, max_points, message FROM scores "
            "WHERE student_id = ? AND session_id = ?", (student, sid))}
        submitted = item["submitted_at"] if item["submitted_at"] is not None else (
            old[3] if old else None)
        new_key = (item["status"], item["message"], item["job_key"], submitted, item["penalty"],
                   item["late"])
        if old is not None and tuple(old) == new_key and old_scores == item["scores"]:
            return "unchanged"
        db.execute("INSERT INTO results (student_id, session_id, status, message, job_key, "
                   "submitted_at, penalty, late, recorded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) "
                   "ON CONFLICT (student_id, session_id) DO UPDATE SET status = excluded.status, "
                   "message = excluded.message, job_key = excluded.job_key, "
                   "submitted_at = excluded.submitted_at, penalty = excluded.penalty, "
                   "late = excluded.late, recorded_at = excluded.recorded_at",
                   (student, sid, *new_key, at))
        db.execute("DELETE FROM scores WHERE student_id = ? AND session_id = ?", (student, sid))
        for qid, (points, qmax, message) in item["scores"].items():
            db.execute("INSERT INTO scores (student_id, session_id, question_id, points, "
                       "max_points, message) VALUES (?, ?, ?, ?, ?, ?)",
                       (student, sid, qid, points, qmax, message))
        kept = [q for (q,) in db.execute("SELECT question_id FROM overrides WHERE student_id = ? "
                                         "AND session_id = ? ORDER BY question_id", (student, sid))]
        detail = f"status {item['status']}, job {item['job_key'][:16] or '-'}"
        if item["penalty"]:
            detail += f"; late penalty {item['penalty']:g}"
        if kept:
            detail += f"; manual points kept for {', '.join(kept)}"
        old_total = (round(max(0.0, sum(p for p, _, _ in old_scores.values()) - old[4]), 6)
                     if old else None)
        new_total = round(max(0.0, sum(p for p, _, _ in item["scores"].values())
                              - item["penalty"]), 6)
        self._audit(db, at=at, who=who, action="record", student=student, session=sid,
                    old=old_total, new=new_total, detail=detail)
        return "inserted" if old is None else "updated"

    # ----------------------------------------------------------------- manual changes

    def _manual_target(self, db, student, session, question) -> tuple[str, str, str, float]:
        st, se = _ident(student, "student"), _ident(session, "session")
        qu = _ident(question, "question")
        if db.execute("SELECT 1 FROM students WHERE student_id = ?", (st,)).fetchone() is None:
            raise ValueError(f"unknown student {st!r} (add them with the roster first)")
        if db.execute("SELECT 1 FROM sessions WHERE session_id = ?", (se,)).fetchone() is None:
            raise ValueError(f"unknown session {se!r}")
        found = db.execute("SELECT max_points FROM questions WHERE session_id = ? AND "
                           "question_id = ?", (se, qu)).fetchone()
        if found is None:
            known = [q for (q,) in db.execute("SELECT question_id FROM questions WHERE "
                                              "session_id = ? ORDER BY position", (se,))]
            raise ValueError(f"session {se} has no question {qu!r} (its questions: "
                             f"{', '.join(known) or 'none recorded yet'})")
        return st, se, qu, float(found[0])

    @staticmethod
    def _current_points(db, st, se, qu) -> tuple[float | None, float | None]:
        """(manual points, automatic points) of one question, None where there are none."""
        manual = db.execute("SELECT points FROM overrides WHERE student_id = ? AND session_id = ? "
                            "AND question_id = ?", (st, se, qu)).fetchone()
        auto = db.execute("SELECT points FROM scores WHERE student_id = ? AND session_id = ? "
                          "AND question_id = ?", (st, se, qu)).fetchone()
        return (manual[0] if manual else None), (auto[0] if auto else None)

    @staticmethod
    def _who_why(who, why) -> tuple[str, str]:
        who, why = _text(who, MAX_ID).strip(), _text(why).strip()
        if not who or not why:
            raise ValueError("a manual change needs who made it and why (--who and --why)")
        return who, why

    def set_manual(self, student: str, session: str, question: str, points: float, *,
                   who: str, why: str, when=None) -> bool:
        """Give manual points to one question of one student; True if anything changed.

        The manual points replace the automatic ones in every table and export, survive
        every later recording of the session (a ``--force`` regrade included), and are
        logged in the audit table with ``who``, ``why`` and ``when``.

        Parameters
        ----------
        student, session, question : str
            Must be known: the student from the roster or a recorded batch, the session
            and the question from a recorded batch.
        points : float
            Between 0 and the question's points.
        who, why : str
            Who makes the change and why (neither may be empty).
        when : datetime or str, optional
            Time of the change (default now).

        Raises
        ------
        ValueError
            For an unknown student, session or question, points out of range, or an empty
            ``who``/``why`` (nothing is changed then).
        """
        return self.set_manual_many([(student, session, question, points, why)], who=who,
                                    when=when) == 1

    def set_manual_many(self, entries: Iterable, *, who: str, when=None) -> int:
        """:meth:`set_manual` for many questions at once, in one transaction: either every
        change is made or, on the first bad entry, none (the ``ValueError`` names it).

        Parameters
        ----------
        entries : iterable of (student, session, question, points, why)
        who : str
        when : datetime or str, optional

        Returns
        -------
        int
            How many entries changed something (the others already had those points).
        """
        at = _iso(when)
        changed = 0
        with self._transaction() as db:
            for student, session, question, points, why in entries:
                who_, why_ = self._who_why(who, why)
                value = _number(points)
                st, se, qu, qmax = self._manual_target(db, student, session, question)
                if value is None or not 0 <= value <= qmax:
                    raise ValueError(f"the points of {st} in {se} {qu} must be a number between "
                                     f"0 and {qmax:g}, got {clean_text(points, 40)!r}")
                manual, auto = self._current_points(db, st, se, qu)
                if manual == value:
                    continue
                db.execute("INSERT INTO overrides (student_id, session_id, question_id, points, "
                           "who, why, at) VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (student_id, "
                           "session_id, question_id) DO UPDATE SET points = excluded.points, "
                           "who = excluded.who, why = excluded.why, at = excluded.at",
                           (st, se, qu, value, who_, why_, at))
                self._audit(db, at=at, who=who_, why=why_, action="manual", student=st,
                            session=se, question=qu,
                            old=manual if manual is not None else auto, new=value,
                            detail="manual points" + (
                                "" if auto is None else f" (automatic: {auto:g})"))
                changed += 1
        return changed

    def clear_manual(self, student: str, session: str, question: str, *, who: str, why: str,
                     when=None) -> bool:
        """Remove the manual points of one question (back to the automatic ones); True if any.

        Parameters and errors are those of :meth:`set_manual` (without ``points``).
        """
        who, why = self._who_why(who, why)
        at = _iso(when)
        with self._transaction() as db:
            st, se, qu, _ = self._manual_target(db, student, session, question)
            manual, auto = self._current_points(db, st, se, qu)
            if manual is None:
                return False
            db.execute("DELETE FROM overrides WHERE student_id = ? AND session_id = ? AND "
                       "question_id = ?", (st, se, qu))
            self._audit(db, at=at, who=who, why=why, action="clear", student=st, session=se,
                        question=qu, old=manual, new=auto, detail="manual points removed")
        return True

    # ----------------------------------------------------------------- reading

    def students(self) -> list[Student]:
        """Every known student, sorted by id."""
        return [Student(*row) for row in self._db.execute(
            "SELECT student_id, name, email FROM students ORDER BY student_id")]

    def sessions(self) -> list[SessionInfo]:
        """Every session, sorted by id (with its questions in notebook order)."""
        questions: dict[str, list] = {}
        for sid, qid, qmax in self._db.execute(
                "SELECT session_id, question_id, max_points FROM questions "
                "ORDER BY session_id, position"):
            questions.setdefault(sid, []).append((qid, qmax))
        return [SessionInfo(sid, name, max_points, weight, tuple(questions.get(sid, ())))
                for sid, name, max_points, weight in self._db.execute(
                    "SELECT session_id, name, max_points, weight FROM sessions "
                    "ORDER BY session_id")]

    def session(self, session_id: str) -> SessionInfo:
        """The session ``session_id`` (``KeyError`` if unknown)."""
        sid = _ident(session_id, "session")
        for info in self.sessions():
            if info.session_id == sid:
                return info
        raise KeyError(f"unknown session {sid!r}")

    def session_table(self, session: str) -> list[SessionRow]:
        """Every known student's grade in ``session``, sorted by student id.

        A student without any grade in the session (no recorded result, no manual
        points) has status ``"missing"`` and no points. Raises ``KeyError`` for an unknown
        session.
        """
        return self._session_rows(self.session(session), self.students())

    def _session_rows(self, info: SessionInfo, students: list[Student]) -> list[SessionRow]:
        """The rows of :meth:`session_table` for a session and the students already read."""
        sid = info.session_id
        results = {r[0]: r[1:] for r in self._db.execute(
            "SELECT student_id, status, message, job_key, submitted_at, recorded_at, penalty, late "
            "FROM results WHERE session_id = ?", (sid,))}
        auto: dict[str, dict] = {}
        for st, qid, points in self._db.execute(
                "SELECT student_id, question_id, points FROM scores WHERE session_id = ?", (sid,)):
            auto.setdefault(st, {})[qid] = points
        manual: dict[str, dict] = {}
        comments: dict[str, dict] = {}
        for st, qid, points, why in self._db.execute(
                "SELECT student_id, question_id, points, why FROM overrides WHERE session_id = ?",
                (sid,)):
            manual.setdefault(st, {})[qid] = points
            comments.setdefault(st, {})[qid] = why
        ids = [q for q, _ in info.questions]
        rows = []
        for student in students:
            st = student.student_id
            result = results.get(st)
            mine = manual.get(st, {})
            if result is None and not any(q in mine for q in ids):
                rows.append(SessionRow(st, student.name, student.email, "missing",
                                       {q: None for q in ids}, (), None, info.max_points,
                                       "", "", None, None))
                continue
            points = {q: float(mine[q]) if q in mine else float(auto.get(st, {}).get(q, 0.0))
                      for q in ids}
            status, message, job_key, submitted, recorded, penalty, late = (
                result or ("manual", "", "", None, None, 0.0, ""))
            rows.append(SessionRow(st, student.name, student.email, status, points,
                                   tuple(q for q in ids if q in mine),
                                   round(max(0.0, sum(points.values()) - penalty), 6),
                                   info.max_points, message, job_key, submitted, recorded,
                                   penalty, late, dict(comments.get(st, {}))))
        return rows

    def course_table(self) -> CourseTable:
        """One row per student, one column per session, and the weighted course total.

        The columns are the sessions with points (``max_points > 0``), sorted by id. A
        cell holds the student's effective points in the session (manual points
        included), or None when the student has no grade in it: a missing session is
        never shown as 0.

        The total is in percent: ``100 * sum(w_s * points_s / max_s) / sum(w_s)`` over the
        sessions ``s`` of weight ``w_s > 0`` that count. With the policy ``"exclude"``
        (default) the sessions that count are those the student has a grade in (None when
        there is none); with ``"zero"`` every session counts, a missing one as 0
        (:meth:`set_policy`).
        """
        sessions = tuple(s for s in self.sessions() if s.max_points > 0)
        policy = self._policy(self._db)
        students = self.students()
        tables = {s.session_id: {r.student: r for r in self._session_rows(s, students)}
                  for s in sessions}
        rows = []
        for student in students:
            st = student.student_id
            points = {s.session_id: tables[s.session_id][st].total for s in sessions}
            missing = tuple(sid for sid, p in points.items() if p is None)
            num = den = 0.0
            for s in sessions:
                value = points[s.session_id]
                if s.weight <= 0 or (value is None and policy == "exclude"):
                    continue
                num += s.weight * (value or 0.0) / s.max_points
                den += s.weight
            total = round(100.0 * num / den, 6) if den > 0 else None
            rows.append(CourseRow(st, student.name, student.email, points, total, missing))
        return CourseTable(sessions, tuple(rows), policy)

    def with_manual_points(self, session_id: str, rows: Iterable) -> list:
        """``rows`` (result rows of one session) with the manual points of the gradebook:
        each overridden question gets its manual points and the comment, and the total is
        recomputed (after the row's ``penalty``). The rows are copies; others pass as they are.

        This is what ``grade --gradebook`` writes into ``grades.csv`` and the feedback
        pages, so that scores given by hand (:mod:`grader.review`) show there and survive
        every rerun.
        """
        sid = _ident(session_id, "session")
        manual: dict[str, dict] = {}
        for st, qid, points, who, why in self._db.execute(
                "SELECT student_id, question_id, points, who, why FROM overrides "
                "WHERE session_id = ?", (sid,)):
            manual.setdefault(st, {})[qid] = (points, who, why)
        out = []
        for row in rows:
            mine = manual.get(row.get("student")) if isinstance(row, dict) else None
            questions = row.get("questions") if mine else None
            if not isinstance(questions, dict):
                out.append(row)
                continue
            questions = {qid: dict(item) if isinstance(item, dict) else item
                         for qid, item in questions.items()}
            for qid, (points, who, why) in mine.items():
                if isinstance(questions.get(qid), dict):
                    questions[qid].update(points=points, message=f"graded by hand ({who}): {why}")
            row = {**row, "questions": questions}
            total = sum(_number(item.get("points")) or 0.0 for item in questions.values()
                        if isinstance(item, dict))
            row["total"] = round(max(0.0, total - (_number(row.get("penalty")) or 0.0)), 6)
            out.append(row)
        return out

    def history(self, student: str | None = None) -> list[AuditEntry]:
        """The audit entries (of one student's grades, or all), oldest first."""
        if student is None:
            cursor = self._db.execute("SELECT * FROM audit ORDER BY seq")
        else:
            cursor = self._db.execute("SELECT * FROM audit WHERE student_id = ? ORDER BY seq",
                                      (_ident(student, "student"),))
        return [AuditEntry(*row) for row in cursor]


def migrate(connection: sqlite3.Connection) -> int:
    """Bring an open database (autocommit mode) to :data:`SCHEMA_VERSION`; return the old version.

    Each migration of :data:`MIGRATIONS` runs in its own transaction together with the
    version bump, so a failure leaves the database at the last completed version.

    Raises
    ------
    GradebookError
        If the database is newer than this module.
    """
    version = connection.execute("PRAGMA user_version").fetchone()[0]
    if version > SCHEMA_VERSION:
        raise GradebookError(f"the gradebook has layout version {version}, newer than this kit's "
                             f"{SCHEMA_VERSION}: update the kit")
    start = version
    while version < SCHEMA_VERSION:
        with _transaction(connection):
            for statement in MIGRATIONS[version]:
                connection.execute(statement)
            connection.execute(f"PRAGMA user_version = {version + 1:d}")
        version += 1
    return start


def record_into(db_path, session, rows, *, submitted_at=None, names=None,
                roster=None) -> RecordSummary:
    """Open the gradebook ``db_path`` and record one batch (see :meth:`Gradebook.record_batch`).

    This is what ``python -m grader grade ... --gradebook DB`` calls after a batch; a
    ``roster`` CSV path, when given, first updates the students' names and emails.
    """
    with Gradebook.open(db_path) as book:
        if roster is not None:
            book.set_roster(read_roster(roster))
        return book.record_batch(session, rows, submitted_at=submitted_at, names=names)


def read_results(out_dir) -> tuple[list[dict], list[str]]:
    """The result rows of a batch output folder (``OUT/results/*.json``) and warnings.

    A file that cannot be read or is not JSON is skipped with a warning.

    Raises
    ------
    FileNotFoundError
        When ``out_dir/results`` is not a folder.
    """
    folder = Path(out_dir) / "results"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder (give a batch's output folder)")
    rows, warnings = [], []
    for path in sorted(folder.glob("*.json")):
        try:
            rows.append(json.loads(path.read_text(encoding="utf-8")))
        except (OSError, ValueError) as exc:
            warnings.append(f"skipped {clean_text(path.name, 200)} ({type(exc).__name__}: "
                            f"{clean_text(exc, 200)})")
    return rows, warnings


def read_roster(path, problems: list | None = None) -> list[dict]:
    """Roster rows ``{"id", "name", "email"}`` from a class CSV (:func:`grader.lms.read_roster`).

    The rows the roster reader skipped (no id, a repeated id) are appended to ``problems``
    as messages when it is given. Raises ``ValueError`` when the file cannot be read.
    """
    from grader import lms

    people, skipped = lms.read_roster(path)
    if problems is not None:
        problems.extend(p.message for p in skipped)
    return [{"id": ident, "name": name or None, "email": email or None}
            for ident, (name, email) in people.items()]


def main_gradebook(argv: list[str]) -> int:
    """The ``gradebook`` command; returns the exit status (:func:`grader.gradebook_cli.main_gradebook`)."""
    from grader.gradebook_cli import main_gradebook as main

    return main(argv)
