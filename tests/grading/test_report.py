"""Reports from strange rows: never an exception, never a control character, never a formula."""

from __future__ import annotations

import csv
import io
import math
import re

import pytest

from grader import authoring, intake, report
from grading_support import SOURCE

#: What must never reach a report: C0 controls (but the CSV/HTML line breaks), DEL, C1
#: controls, bidirectional embeddings/overrides/isolates, zero-width and BOM characters.
FORBIDDEN = re.compile("[\x00-\x09\x0b-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028\u2029"
                       "\u202a-\u202e\u2060-\u2069\ufeff]")
HOSTILE = ["\x1b[2J\x1b[31mroot", "\x1b]0;title\x07", "\x9b31m", "bob\u202egpj.exe", "lone\ud800",
           "tab\tand\nnewline\r", "nul\x00", "\u2066iso\u2069", "=HYPERLINK(\"http://x\")", "+1", "-2",
           "@SUM(A1)", "\t=1", "<script>alert(1)</script>"]


@pytest.fixture(scope="module")
def session():
    return authoring.load_session(SOURCE)


def good_row(session, student, **changes) -> dict:
    row = {"schema": 1, "student": student, "session": session.session_id, "job_key": "k" * 64,
           "status": "ok", "message": "", "isolation": "none",
           "questions": {q.id: {"points": float(q.points), "max": q.points, "message": "correct"}
                         for q in session.questions},
           "total": float(session.max_points), "max": session.max_points, "seconds": 1.0}
    row.update(changes)
    return row


def strange_rows(session) -> list:
    qid = session.questions[0].id
    rows = [good_row(session, s, message=s) for s in HOSTILE]
    rows += [
        good_row(session, "a\x1b"), good_row(session, "a\x07"),  # clean to the same text
        good_row(session, "huge", message="\x1b[31m" * 10 + "x" * 5_000_000),
        good_row(session, "nan", total=math.nan, max=math.inf,
                 questions={qid: {"points": math.nan, "max": -math.inf, "message": None}}),
        good_row(session, "odd-status-1", status=None), good_row(session, "odd-status-2", status=3),
        good_row(session, "odd-status-3", status="\x1b[32mok"), good_row(session, "odd-status-4", status="x" * 999),
        good_row(session, "no-questions", questions="lots"), good_row(session, "item-text", questions={qid: "2"}),
        good_row(session, "text-points", total="ten", questions={qid: {"points": "1e9999"}}),
        good_row(session, "extra-question", questions={"q99\x1b": {"points": 5}}),
        {"student": "bare"}, {}, {"student": 7}, {"student": None, "total": 1e308},
        {"student": ["a", "list"], "message": {"nested": "\x1b[31m"}},
        None, "not a row", 42,
    ]
    return rows


def assert_clean(text: str, where: str) -> None:
    text.encode("utf-8")  # strict: no lone surrogate
    bad = FORBIDDEN.search(text.replace("\r\n", "\n"))
    assert bad is None, f"{where}: {bad.group()!r} at {bad.start()}"


def test_strange_rows_make_clean_reports(session, tmp_path):
    rows = strange_rows(session)
    report.write_reports(session, rows, tmp_path)
    table = (tmp_path / "grades.csv").read_bytes().decode("utf-8")
    assert_clean(table, "grades.csv")
    parsed = list(csv.reader(io.StringIO(table)))
    assert len(parsed) == 1 + len(rows)
    assert all(len(line) == len(parsed[0]) for line in parsed)
    for line in parsed[1:]:
        for cell in (line[0], line[-2], line[-1]):
            assert not cell.startswith(("=", "+", "-", "@", "\t", "\r")), line
        for cell in line[1:-2]:
            assert math.isfinite(float(cell))
    assert len(table) < 200_000  # the 5 MB message was cut
    pages = sorted((tmp_path / "feedback").iterdir())
    for page in pages + [tmp_path / "summary.html"]:
        text = page.read_bytes().decode("utf-8")
        assert_clean(text, page.name)
        assert "<script>alert" not in text
    summary = (tmp_path / "summary.html").read_text()
    assert summary.count('src="data:image/png;base64,') == 2


def test_each_distinct_id_keeps_its_own_page(session, tmp_path):
    rows = [good_row(session, s) for s in ("a\x1b", "a\x07", "José", "Jos~C3~A9", "x" * 240, "x" * 239 + "y")]
    report.write_reports(session, rows, tmp_path)
    pages = sorted(p.name for p in (tmp_path / "feedback").iterdir())
    assert pages == sorted(f"{intake.file_key(r['student'])}.html" for r in rows)
    assert len(pages) == len(rows)
    assert all(len(name) <= intake.MAX_KEY_BYTES + len(".html") for name in pages)


def test_each_writer_alone_takes_strange_rows(session):
    rows = strange_rows(session)
    assert_clean(report.grades_csv(session, rows), "grades_csv")
    assert_clean(report.summary_html(session, rows), "summary_html")
    assert_clean(report.summary_html(session, []), "empty summary")
    for row in rows:
        assert_clean(report.feedback_html(session, row), f"feedback of {row!r:.40}")


def test_canonical_rows_keep_what_is_sane(session):
    row = report.canonical_row(session, good_row(session, "\x1b[31meve", message="late\n"))
    assert row["student"] == "?[31meve" and row["key"] == intake.file_key("\x1b[31meve")
    assert row["message"] == "late " and row["status"] == "ok" and row["total"] == session.max_points
    assert list(row["questions"]) == list(session.ids)
    blank = report.canonical_row(session, None)
    assert blank["total"] == 0.0 and blank["status"] == "" and blank["student"] == ""
    assert all(q == {"points": 0.0, "max": blank["questions"][qid]["max"], "message": "not graded"}
               for qid, q in blank["questions"].items())


def test_feedback_shows_cleaned_ids_and_messages(session):
    page = report.feedback_html(session, good_row(session, "\x1b]0;x\x07<b>eve", status="\x1b[31mweird",
                                                  message="\u202eevil"))
    assert "?]0;x?&lt;b&gt;eve" in page and "?[31mweird" in page and "?evil" in page


@pytest.mark.parametrize("x, shown", [(2, "2"), (2.0, "2"), (1 / 3, "0.3333"), (math.nan, "0"),
                                      (math.inf, "0"), (None, "0"), ("3", "3"), ("x", "0"),
                                      (10**400, "0")])
def test_points_are_always_a_finite_number(x, shown):
    assert report.format_points(x) == shown


def test_atomic_writes_take_any_text_and_long_names(tmp_path):
    report.write_atomically(tmp_path / "a.json", '{"m": "lone \ud800 surrogate \x1b"}')
    assert (tmp_path / "a.json").read_bytes().decode("utf-8") == '{"m": "lone ? surrogate \x1b"}'
    name = "n" * 250 + ".json"  # the longest names leave no room for a temporary suffix
    report.write_atomically(tmp_path / name, "{}")
    assert (tmp_path / name).read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["a.json", name])
