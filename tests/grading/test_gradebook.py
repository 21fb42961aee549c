"""The course gradebook (grader.gradebook) and the LMS exports (grader.exports).

Fast: no kernel runs. Result rows are written by hand in the layout of grader.batch; the
expected CSV texts are written by hand too.
"""

from __future__ import annotations

import csv
import io
import json
import sqlite3
from types import SimpleNamespace

import pytest

from grader import authoring, exports, gradebook, skip_unused_import_cost
from grader.gradebook import Gradebook, GradebookError, main_gradebook
from grader.text import clean_text
from grading_support import SOURCE

WHEN = "2026-01-05T10:00:00Z"


def row(student, session, points: dict, maxima: dict, *, key="key-1", status="ok", **extra):
    """A result row as grader.batch writes it."""
    questions = {q: {"points": p, "max": maxima[q], "message": f"{q} checked"}
                 for q, p in points.items()}
    out = {"schema": 2, "student": student, "session": session, "job_key": key,
           "status": status, "message": "", "isolation": "none", "questions": questions,
           "total": sum(points.values()), "max": sum(maxima.values()), "seconds": 1.5,
           "attempts": 1}
    out.update(extra)
    return out


H01 = {"q1": 2, "q2": 3}
H02 = {"q1": 10}


def h01(student, q1, q2, **kw):
    return row(student, "H01", {"q1": q1, "q2": q2}, H01, **kw)


def h02(student, q1, **kw):
    return row(student, "H02", {"q1": q1}, H02, **kw)


#: The questions of the fixture session H00 (tests/fixtures/session).
H00 = {"q1": 2, "q2": 2, "q3": 3, "q4": 3}


@pytest.fixture(scope="module")
def fixture_session():
    """The fixture session H00, read once (reading a source validates it: slow-ish)."""
    skip_unused_import_cost()  # as the command line does
    return authoring.load_session(SOURCE)


@pytest.fixture
def db(tmp_path):
    return tmp_path / "course" / "grades.db"


def session_like(session_id: str, name: str, maxima: dict):
    """What record_batch reads of a grader.authoring.Session."""
    questions = [SimpleNamespace(id=q, points=p) for q, p in maxima.items()]
    return SimpleNamespace(session_id=session_id, name=name, questions=questions,
                           max_points=sum(maxima.values()))


def small_course(book: Gradebook) -> None:
    """The hand-made course of the export tests (expected texts below)."""
    book.set_roster([{"id": "101", "name": "Ann Lee", "email": "ann@uni.edu"},
                     {"id": "102", "name": "Bo, Jr.", "email": "bo@uni.edu"},
                     {"id": "103", "name": '=HYPERLINK("http://x")', "email": ""}])
    book.record_batch(session_like("H01", "bakery", H01),
                      [h01("101", 2, 1.5), h01("102", 0, 2.25), h01("103", 1, 1 / 3)], when=WHEN)
    book.record_batch(session_like("H02", "casino", H02), [h02("101", 7.5), h02("103", 10)],
                      when=WHEN)
    book.set_weights({"H01": 1, "H02": 3})
    book.set_manual("102", "H01", "q1", 1, who="ta-jo", why="partial credit", when=WHEN)


# --------------------------------------------------------------------------- recording

def test_record_then_session_table(db):
    with Gradebook.open(db) as book:
        summary = book.record_batch("H01", [h01("101", 2, 1.5), h01("102", 0, 3)],
                                    submitted_at={"101": "2026-01-04T09:30:00+01:00"}, when=WHEN,
                                    names={"101": "Ann"})
        assert summary.inserted == ("101", "102") and not summary.updated and not summary.skipped
        rows = {r.student: r for r in book.session_table("H01")}
        assert rows["101"].points == {"q1": 2.0, "q2": 1.5}
        assert rows["101"].total == 3.5 and rows["101"].max_points == 5
        assert rows["101"].name == "Ann" and rows["101"].status == "ok"
        assert rows["101"].job_key == "key-1"
        assert rows["101"].submitted_at == "2026-01-04T08:30:00Z"
        assert rows["101"].recorded_at == WHEN and rows["102"].submitted_at is None
        assert book.session("H01").questions == (("q1", 2.0), ("q2", 3.0))


def test_recording_the_same_rows_twice_changes_nothing(db):
    rows = [h01("101", 2, 1.5), h01("102", 0, 3)]
    with Gradebook.open(db) as book:
        book.record_batch("H01", rows, when=WHEN)
        before = (book.session_table("H01"), book.history())
        again = book.record_batch("H01", rows, when="2026-02-01T00:00:00Z")
        assert again.unchanged == ("101", "102") and not again.inserted and not again.updated
        assert (book.session_table("H01"), book.history()) == before


def test_a_changed_row_updates_the_record(db):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 2, 1.5), h01("102", 0, 3)], when=WHEN)
        summary = book.record_batch("H01", [h01("101", 2, 3, key="key-2")],
                                    when="2026-01-06T10:00:00Z")
        assert summary.updated == ("101",) and not summary.inserted
        rows = {r.student: r for r in book.session_table("H01")}
        assert rows["101"].total == 5 and rows["101"].job_key == "key-2"
        assert rows["101"].recorded_at == "2026-01-06T10:00:00Z"
        assert rows["102"].total == 3  # not in this batch: kept
        last = book.history("101")[-1]
        assert (last.action, last.old_points, last.new_points) == ("record", 3.5, 5.0)


def test_rows_that_are_not_grades_are_skipped(db):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 2, 1.5)], when=WHEN)
        transient = h01("101", 0, 0, key="key-9", status="transient", transient=True)
        summary = book.record_batch("H01", [transient, h02("102", 3), "junk", {"student": ""}],
                                    when=WHEN)
        assert len(summary.skipped) == 4 and not summary.updated and not summary.inserted
        assert "transient" in summary.skipped[0] and "H02" in summary.skipped[1]
        assert book.session_table("H01")[0].total == 3.5
        assert [s.student_id for s in book.students()] == ["101"]


def test_a_crash_while_recording_leaves_the_previous_state(db, monkeypatch):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 2, 1.5), h01("102", 0, 3)], when=WHEN)
        before = (book.session_table("H01"), book.history(), book.sessions())
        real = Gradebook._write_result
        calls = []

        def dying(self, *args):
            calls.append(1)
            if len(calls) == 2:
                raise RuntimeError("power cut")
            return real(self, *args)

        monkeypatch.setattr(Gradebook, "_write_result", dying)
        with pytest.raises(RuntimeError):
            book.record_batch("H01", [h01("101", 0, 0, key="x"), h01("102", 1, 1, key="y"),
                                      h01("104", 1, 1)], when=WHEN)
        assert (book.session_table("H01"), book.history(), book.sessions()) == before
    with Gradebook.open(db) as book:  # and so it is on disk
        assert book.session_table("H01") == before[0]


def test_record_with_the_session_source(db, fixture_session):
    session = fixture_session
    points = {"q1": 2, "q2": 0, "q3": 3, "q4": 1.5}
    maxima = {q.id: q.points for q in session.questions}
    with Gradebook.open(db) as book:
        book.record_batch(session, [row("ann", session.session_id, points, maxima)], when=WHEN)
        info = book.session(session.session_id)
        assert (info.name, info.max_points) == (session.name, session.max_points)
        assert [q for q, _ in info.questions] == list(session.ids)
        assert book.session_table(session.session_id)[0].total == 6.5


# --------------------------------------------------------------------------- manual points

def test_manual_points_survive_rerecording_and_forced_regrades(db):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 0, 1.5), h01("102", 0, 3)], when=WHEN)
        assert book.set_manual("101", "H01", "q1", 2, who="Prof. X", why="typo in the statement",
                               when="2026-01-07T08:00:00Z")
        assert not book.set_manual("101", "H01", "q1", 2, who="Prof. X", why="again")
        # the same rows again, then a --force regrade (same key, new scores), then a new hand-in
        book.record_batch("H01", [h01("101", 0, 1.5), h01("102", 0, 3)], when=WHEN)
        book.record_batch("H01", [h01("101", 0, 2), h01("102", 0, 3)], when=WHEN)
        book.record_batch("H01", [h01("101", 0, 3, key="key-2")], when=WHEN)
        r = {x.student: x for x in book.session_table("H01")}["101"]
        assert r.points == {"q1": 2.0, "q2": 3.0} and r.manual == ("q1",) and r.total == 5
        manual = [e for e in book.history("101") if e.action == "manual"]
        assert len(manual) == 1
        entry = manual[0]
        assert (entry.who, entry.why, entry.at) == ("Prof. X", "typo in the statement",
                                                   "2026-01-07T08:00:00Z")
        assert (entry.question, entry.old_points, entry.new_points) == ("q1", 0.0, 2.0)
        assert "manual points kept for q1" in book.history("101")[-1].detail
        assert all(e.student == "101" for e in book.history("101"))
        assert book.clear_manual("101", "H01", "q1", who="Prof. X", why="undo", when=WHEN)
        r = {x.student: x for x in book.session_table("H01")}["101"]
        assert r.points["q1"] == 0 and r.manual == ()
        assert book.history("101")[-1].action == "clear"


def test_manual_points_for_a_student_without_submission(db):
    with Gradebook.open(db) as book:
        book.set_roster([{"id": "105", "name": "Paper Pat"}])
        book.record_batch("H01", [h01("101", 2, 3)], when=WHEN)
        assert book.session_table("H01")[1].status == "missing"
        book.set_manual("105", "H01", "q2", 3, who="ta", why="handed in on paper")
        r = book.session_table("H01")[1]
        assert (r.student, r.status, r.points, r.total) == ("105", "manual",
                                                             {"q1": 0.0, "q2": 3.0}, 3.0)


@pytest.mark.parametrize("change, word", [
    (dict(student="nobody"), "unknown student"),
    (dict(session="H09"), "unknown session"),
    (dict(question="q7"), "no question"),
    (dict(points=2.5), "between 0 and 2"),
    (dict(points=-1), "between 0 and 2"),
    (dict(points=float("nan")), "between 0 and 2"),
    (dict(who=" "), "who"),
    (dict(why=""), "why"),
])
def test_manual_changes_are_checked(db, change, word):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 2, 3)], when=WHEN)
        args = dict(student="101", session="H01", question="q1", points=1, who="ta", why="x")
        args.update(change)
        with pytest.raises(ValueError, match=word):
            book.set_manual(args.pop("student"), args.pop("session"), args.pop("question"),
                            args.pop("points"), **args)
        assert book.session_table("H01")[0].points["q1"] == 2
        assert [e.action for e in book.history()] == ["record"]


def test_the_audit_table_is_append_only(db):
    with Gradebook.open(db) as book:
        book.record_batch("H01", [h01("101", 2, 3)], when=WHEN)
        book.set_manual("101", "H01", "q1", 1, who="ta", why="x")
    con = sqlite3.connect(db)
    try:
        for sql in ("UPDATE audit SET who = 'someone else'", "DELETE FROM audit"):
            with pytest.raises(sqlite3.IntegrityError, match="append-only"):
                con.execute(sql)
        assert con.execute("SELECT count(*) FROM audit").fetchone()[0] == 2
    finally:
        con.close()


# --------------------------------------------------------------------------- migrations

#: The layout of version 1, as written by the first gradebook (by hand, not from the module).
VERSION_1 = """
CREATE TABLE students (student_id TEXT PRIMARY KEY, name TEXT NOT NULL DEFAULT '',
                       email TEXT NOT NULL DEFAULT '');
CREATE TABLE sessions (session_id TEXT PRIMARY KEY, name TEXT NOT NULL DEFAULT '',
                       max_points REAL NOT NULL DEFAULT 0);
CREATE TABLE questions (session_id TEXT NOT NULL REFERENCES sessions(session_id) ON DELETE CASCADE,
                        question_id TEXT NOT NULL, position INTEGER NOT NULL,
                        max_points REAL NOT NULL, PRIMARY KEY (session_id, question_id));
CREATE TABLE results (student_id TEXT NOT NULL REFERENCES students(student_id),
                      session_id TEXT NOT NULL REFERENCES sessions(session_id),
                      status TEXT NOT NULL, message TEXT NOT NULL DEFAULT '',
                      job_key TEXT NOT NULL DEFAULT '', submitted_at TEXT,
                      recorded_at TEXT NOT NULL, PRIMARY KEY (student_id, session_id));
CREATE TABLE scores (student_id TEXT NOT NULL, session_id TEXT NOT NULL,
                     question_id TEXT NOT NULL, points REAL NOT NULL, max_points REAL NOT NULL,
                     message TEXT NOT NULL DEFAULT '',
                     PRIMARY KEY (student_id, session_id, question_id),
                     FOREIGN KEY (student_id, session_id)
                         REFERENCES results(student_id, session_id) ON DELETE CASCADE);
INSERT INTO students VALUES ('101', 'Ann Lee', 'ann@uni.edu');
INSERT INTO sessions VALUES ('H01', 'bakery', 5);
INSERT INTO questions VALUES ('H01', 'q1', 0, 2), ('H01', 'q2', 1, 3);
INSERT INTO results VALUES ('101', 'H01', 'ok', 'fine', 'key-1', NULL, '2025-10-01T12:00:00Z');
INSERT INTO scores VALUES ('101', 'H01', 'q1', 2, 2, 'q1 checked'),
                          ('101', 'H01', 'q2', 1.5, 3, 'q2 checked');
PRAGMA user_version = 1;
"""


def test_a_version_1_database_is_migrated_with_its_data(db):
    db.parent.mkdir(parents=True)
    con = sqlite3.connect(db)
    con.executescript(VERSION_1)
    con.close()
    with Gradebook.open(db) as book:
        r = book.session_table("H01")[0]
        assert (r.student, r.name, r.email, r.points, r.total, r.message, r.recorded_at) == (
            "101", "Ann Lee", "ann@uni.edu", {"q1": 2.0, "q2": 1.5}, 3.5, "fine",
            "2025-10-01T12:00:00Z")
        assert book.session("H01").weight == 1.0 and book.course_table().missing_policy == "exclude"
        assert book.record_batch("H01", [h01("101", 2, 1.5, message="fine")]).unchanged == ("101",)
        book.set_manual("101", "H01", "q2", 3, who="ta", why="after the migration")
        assert book.session_table("H01")[0].total == 5
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA user_version").fetchone()[0] == gradebook.SCHEMA_VERSION == 4
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        con.close()


def test_newer_or_foreign_files_are_refused(db, tmp_path):
    db.parent.mkdir(parents=True)
    con = sqlite3.connect(db)
    con.execute("PRAGMA user_version = 99")
    con.close()
    with pytest.raises(GradebookError, match="newer"):
        with Gradebook.open(db):
            pass
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database at all, just text" * 100)
    with pytest.raises(GradebookError, match="not a usable gradebook"):
        with Gradebook.open(junk):
            pass


# --------------------------------------------------------------------------- course table

def test_weighting_and_missing_sessions(db):
    with Gradebook.open(db) as book:
        small_course(book)
        table = book.course_table()
        assert [s.session_id for s in table.sessions] == ["H01", "H02"]
        rows = {r.student: r for r in table.rows}
        assert rows["101"].points == {"H01": 3.5, "H02": 7.5}
        assert rows["101"].total == pytest.approx(100 * (0.7 * 1 + 0.75 * 3) / 4)  # 73.75
        assert rows["102"].points == {"H01": 3.25, "H02": None}  # missing, not 0
        assert rows["102"].missing == ("H02",)
        assert rows["102"].total == pytest.approx(65.0)  # the sessions it has
        assert rows["103"].total == pytest.approx(100 * (4 / 15 + 3) / 4, abs=1e-4)
        book.set_policy("zero", who="prof")
        rows = {r.student: r for r in book.course_table().rows}
        assert rows["102"].points["H02"] is None
        assert rows["102"].total == pytest.approx(100 * 0.65 / 4)  # 16.25
        book.set_weights({"H02": 0})
        assert {r.student: r for r in book.course_table().rows}["102"].total == pytest.approx(65.0)
        assert [e.action for e in book.history() if e.student is None][-2:] == ["policy", "weight"]
        with pytest.raises(ValueError, match="weight"):
            book.set_weights({"H01": -1})
        with pytest.raises(ValueError, match="policy"):
            book.set_policy("drop")


def test_a_student_with_no_grade_at_all(db):
    with Gradebook.open(db) as book:
        book.set_roster([{"id": "200", "name": "New", "email": "new@uni.edu"}])
        book.record_batch("H01", [h01("101", 2, 3)], when=WHEN)
        row200 = {r.student: r for r in book.course_table().rows}["200"]
        assert row200.points == {"H01": None} and row200.total is None
        assert "200" not in exports.canvas_export(book).text


# --------------------------------------------------------------------------- exports

MOODLE_COURSE = ("Email address,Full name,H01 bakery,H02 casino\n"
                 "ann@uni.edu,Ann Lee,3.5,7.5\n"
                 'bo@uni.edu,"Bo, Jr.",3.25,\n')

MOODLE_SESSION_BY_ID = ("ID,Full name,H01 bakery\n"
                        "101,Ann Lee,3.5\n"
                        '102,"Bo, Jr.",3.25\n'
                        '103,"\'=HYPERLINK(""http://x"")",1.3333\n')

CANVAS_COURSE = ("Student,ID,SIS User ID,SIS Login ID,Section,H01 bakery (1234),H02 casino (5678)\n"
                 "Points Possible,,,,,5,10\n"
                 "Ann Lee,101,,,,3.5,7.5\n"
                 '"Bo, Jr.",102,,,,3.25,\n'
                 '"\'=HYPERLINK(""http://x"")",103,,,,1.3333,10\n')

CANVAS_SESSION = ("Student,ID,SIS User ID,SIS Login ID,Section,H02 casino (5678)\n"
                  "Points Possible,,,,,10\n"
                  "Ann Lee,101,,,,7.5\n"
                  '"\'=HYPERLINK(""http://x"")",103,,,,10\n')


def test_moodle_export_exact_text(db, tmp_path):
    with Gradebook.open(db) as book:
        small_course(book)
        course = exports.moodle_export(book)
        assert course.text == MOODLE_COURSE and course.bom and course.rows == 2
        assert "103" in course.warnings[0]  # no email address: left out, and said so
        session = exports.moodle_export(book, "H01", identify_by="id")
        assert session.text == MOODLE_SESSION_BY_ID and not session.warnings
        out = tmp_path / "moodle.csv"
        course.write(out)
        assert out.read_bytes() == b"\xef\xbb\xbf" + MOODLE_COURSE.encode("utf-8")
        with pytest.raises(KeyError):
            exports.moodle_export(book, "H09")
        with pytest.raises(ValueError):
            exports.moodle_export(book, identify_by="username")


def test_canvas_export_exact_text(db, tmp_path):
    with Gradebook.open(db) as book:
        small_course(book)
        course = exports.canvas_export(book, assignment_ids={"H01": "1234", "H02": "5678"})
        assert course.text == CANVAS_COURSE and not course.bom and not course.warnings
        session = exports.canvas_export(book, "H02", assignment_ids={"H02": "5678"})
        assert session.text == CANVAS_SESSION
        out = tmp_path / "canvas.csv"
        session.write(out)
        assert out.read_bytes() == CANVAS_SESSION.encode("utf-8")  # no byte-order mark
        untitled = exports.canvas_export(book, "H02")
        assert untitled.text.splitlines()[0].endswith(",Section,H02 casino")
        assert "no Canvas assignment id for H02" in untitled.warnings[0]
        with pytest.raises(ValueError, match="number"):
            exports.canvas_export(book, assignment_ids={"H01": "12; DROP"})
        with pytest.raises(ValueError, match="not exported"):
            exports.canvas_export(book, "H02", assignment_ids={"H01": "1"})


@pytest.mark.parametrize("value, text", [(3, "3"), (2.5, "2.5"), (1 / 3, "0.3333"),
                                         (2 / 3, "0.6667"), (1234567.25, "1234567.25"),
                                         (0.00001, "0"), (None, "")])
def test_points_use_a_decimal_point(value, text):
    assert exports.points_cell(value) == text


@pytest.mark.parametrize("name", ["=1+2", "+1", "-2", "@SUM(A1)", "\t=1", "\r=1"])
def test_formula_cells_are_text(db, name):
    with Gradebook.open(db) as book:
        book.set_roster([{"id": "101", "name": name, "email": name + "@x.org"}])
        book.record_batch("H01", [h01("101", 2, 3)], when=WHEN)
        shown = clean_text(name)  # a tab or carriage return becomes a space
        shown = "'" + shown if shown.startswith(("=", "+", "-", "@")) else shown
        for export in (exports.moodle_export(book), exports.canvas_export(book),
                       exports.moodle_export(book, identify_by="id")):
            cells = [cell for line in csv.reader(io.StringIO(export.text)) for cell in line]
            assert shown in cells  # the student's row is there, its name quoted
            for cell in cells:
                assert not cell.startswith(("=", "+", "-", "@", "\t", "\r")), cell


HOSTILE = ["Robert'); DROP TABLE students;--", 'say "hi", then leave', "x' OR '1'='1",
           "\x1b[31mred\x1b[0m", "bell\x07 nul\x00", "rtl\u202egpj.exe", "🎓 Zoë 学生",
           "new\nline", "lone\ud800"]


def test_hostile_names_are_plain_data(db):
    with Gradebook.open(db) as book:
        rows = [h01(f"s{i} {text}", 1, 2) for i, text in enumerate(HOSTILE)]
        book.record_batch("H01", rows, names={f"s{i} {t}": t for i, t in enumerate(HOSTILE)},
                          when=WHEN)
        book.set_roster([{"id": "s0 " + HOSTILE[0], "email": HOSTILE[2]}])
        table = book.session_table("H01")
        assert len(table) == len(HOSTILE) and all(r.total == 3 for r in table)
        stored = {r.student: r.name for r in table}
        assert stored["s0 " + HOSTILE[0]] == HOSTILE[0]
        assert stored["s6 " + HOSTILE[6]] == "🎓 Zoë 学生"
        for student, name in stored.items():
            for text in (student, name):
                assert not any(ord(c) < 32 or 0x7f <= ord(c) < 0xa0 or c == "\u202e"
                               for c in text), text
                text.encode("utf-8")  # no lone surrogate
        book.set_manual("s0 " + HOSTILE[0], "H01", "q1", 0, who=HOSTILE[1], why=HOSTILE[3])
        assert book.history("s0 " + HOSTILE[0])[-1].who == HOSTILE[1]
        for export in (exports.moodle_export(book, identify_by="id"),
                       exports.canvas_export(book)):
            parsed = list(csv.reader(io.StringIO(export.text)))
            widths = {len(line) for line in parsed}
            assert len(widths) == 1  # quotes and commas never shift a column
            assert not any(c in export.text for c in "\x1b\x00\x07\u202e")
        assert len(book.students()) == len(HOSTILE)
    con = sqlite3.connect(db)
    try:
        tables = {name for (name,) in con.execute("SELECT name FROM sqlite_master")}
        assert {"students", "results", "scores", "audit", "overrides"} <= tables
    finally:
        con.close()


# --------------------------------------------------------------------------- command line

def write_batch(out, rows, broken: bool = True):
    results = out / "results"
    results.mkdir(parents=True, exist_ok=True)
    for r in rows:
        (results / f"{r['student']}.json").write_text(json.dumps(r), encoding="utf-8")
    if broken:
        (results / "broken.json").write_text("{ not json", encoding="utf-8")


def test_command_line_end_to_end(tmp_path, capsys, fixture_session):
    maxima = {q.id: q.points for q in fixture_session.questions}
    assert maxima == H00
    db = str(tmp_path / "course.db")
    out = tmp_path / "out-H00"
    write_batch(out, [row("101", "H00", {"q1": 2, "q2": 2, "q3": 0, "q4": 1.5}, maxima),
                      row("102", "H00", {"q1": 0, "q2": 2, "q3": 3, "q4": 3}, maxima)])
    roster = tmp_path / "roster.csv"
    roster.write_text("\ufeffID,Name,Email\n101,Ann Lee,ann@uni.edu\n102,Bo,bo@uni.edu\n"
                      "101,Ann Again,ann2@uni.edu\n", encoding="utf-8")

    assert main_gradebook([db, "roster", str(roster)]) == 0
    captured = capsys.readouterr()
    assert "2 student(s) in the roster" in captured.out
    assert "warning: roster row 3 repeats the id 101; the first is kept" in captured.err
    assert main_gradebook([db, "record", str(out), str(SOURCE)]) == 0
    captured = capsys.readouterr()
    assert "2 new" in captured.out and "broken.json" in captured.err
    assert main_gradebook([db, "record", str(out), "H00"]) == 0
    assert "2 unchanged" in capsys.readouterr().out

    assert main_gradebook([db, "set", "3", "--student", "101", "--session", "H00",
                           "--question", "q3", "--who", "prof", "--why", "regrade request"]) == 0
    assert main_gradebook([db, "weights", "H00=2"]) == 0
    capsys.readouterr()
    assert main_gradebook([db, "show"]) == 0
    shown = capsys.readouterr().out.splitlines()
    assert shown[0] == "student\tname\tH00\ttotal %"
    assert shown[1] == "101\tAnn Lee\t8.5\t85"
    assert shown[-1] == "weights: H00=2; missing sessions: exclude"
    assert main_gradebook([db, "show", "--session", "H00"]) == 0
    assert "101\tAnn Lee\t2\t2\t3\t1.5\t0\t8.5\t10\tok\tq3" in capsys.readouterr().out
    assert main_gradebook([db, "history", "--student", "101"]) == 0
    history = capsys.readouterr().out
    assert "manual\tprof\t101 H00 q3\t0 -> 3\tregrade request" in history

    moodle, canvas = tmp_path / "moodle.csv", tmp_path / "canvas.csv"
    assert main_gradebook([db, "export", "moodle", "--out", str(moodle)]) == 0
    assert moodle.read_bytes().decode("utf-8") == (
        "\ufeffEmail address,Full name,H00 fixture\nann@uni.edu,Ann Lee,8.5\nbo@uni.edu,Bo,8\n")
    assert main_gradebook([db, "export", "canvas", "--session", "H00", "--out", str(canvas),
                           "--canvas-assignment", "H00=42"]) == 0
    assert canvas.read_text(encoding="utf-8") == (
        "Student,ID,SIS User ID,SIS Login ID,Section,H00 fixture (42)\n"
        "Points Possible,,,,,10\nAnn Lee,101,,,,8.5\nBo,102,,,,8\n")


@pytest.mark.parametrize("argv, word", [
    ([], "required"),
    (["set", "1", "--student", "nobody", "--session", "H00", "--question", "q1",
      "--who", "a", "--why", "b"], "unknown student"),
    (["set", "5", "--student", "101", "--session", "H00", "--question", "q1",
      "--who", "a", "--why", "b"], "between 0 and 2"),
    (["set", "1", "--student", "101", "--session", "H00", "--question", "q1"], "--who"),
    (["weights", "H00"], "SESSION=VALUE"),
    (["weights", "H00=heavy"], "weight"),
    (["record", "no-such-folder", "H00"], "not a folder"),
    (["export", "moodle", "--session", "H09", "--out", "x.csv"], "unknown session"),
    (["export", "canvas", "--out", "x.csv", "--canvas-assignment", "H00=abc"], "number"),
    (["export", "blackboard", "--out", "x.csv"], "invalid choice"),
])
def test_command_line_usage_errors(tmp_path, capsys, monkeypatch, argv, word):
    monkeypatch.chdir(tmp_path)
    db = str(tmp_path / "course.db")
    write_batch(tmp_path / "out", [row("101", "H00", {"q1": 2, "q2": 2, "q3": 3, "q4": 3}, H00)],
                broken=False)
    assert main_gradebook([db, "record", str(tmp_path / "out"), "H00"]) == 0
    capsys.readouterr()
    assert main_gradebook(([db] if argv else []) + argv) == 2
    assert word in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_command_line_help_and_broken_database(tmp_path, capsys):
    assert main_gradebook(["--help"]) == 0
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not sqlite" * 200)
    assert main_gradebook([str(junk), "show"]) == 1
    assert "not a usable gradebook" in capsys.readouterr().err


def test_record_into_after_a_batch(tmp_path):
    db = tmp_path / "course.db"
    rows = [h01("101", 2, 1.5), h01("102", 1, 0)]
    first = gradebook.record_into(db, "H01", rows, submitted_at="2026-01-04T09:00:00Z")
    assert first.inserted == ("101", "102")
    assert gradebook.record_into(db, "H01", rows).unchanged == ("101", "102")
    with Gradebook.open(db) as book:
        assert {r.submitted_at for r in book.session_table("H01")} == {"2026-01-04T09:00:00Z"}


def test_command_line_unset_and_policy(tmp_path, capsys):
    db = str(tmp_path / "course.db")
    write_batch(tmp_path / "out", [row("101", "H00", {"q1": 0, "q2": 2, "q3": 3, "q4": 3}, H00)],
                broken=False)
    assert main_gradebook([db, "record", str(tmp_path / "out"), "H00"]) == 0
    target = ["--student", "101", "--session", "H00", "--question", "q1", "--who", "ta"]
    assert main_gradebook([db, "set", "2", *target, "--why", "late fix"]) == 0
    assert main_gradebook([db, "unset", *target, "--why", "oops"]) == 0
    assert main_gradebook([db, "unset", *target, "--why", "again"]) == 0
    assert main_gradebook([db, "policy", "zero"]) == 0
    assert main_gradebook([db, "policy", "sometimes"]) == 2
    out = capsys.readouterr().out
    assert "changed\nchanged\nnothing to change\n" in out
    with Gradebook.open(db) as book:
        assert book.session_table("H00")[0].points["q1"] == 0
        assert [e.action for e in book.history()] == ["record", "manual", "clear", "policy"]
        assert book.course_table().missing_policy == "zero"
