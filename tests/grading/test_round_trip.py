"""A term of two sessions, end to end through the command line, as an instructor runs it.

H00 comes from a Moodle download (a resubmission, a student who sent nothing), H98 from a
Canvas download (a resubmission, work two days late, work after the hard deadline) and has
two questions graded by hand, scored through the review sheets. One student of H00 is
regraded alone. The Moodle and Canvas files that come out are compared with expectations
written by hand from the rules (``grader/late.py``, ``grader/exports.py``), not from a run.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from pathlib import Path

import pytest

from grader import cli
from grading_support import FIXTURE, LEVEL, filled, untouched

ESSAY_SOURCE = FIXTURE / "solutions" / "essay.ipynb"
ESSAY_STUDENT = FIXTURE / "notebooks" / "essay.ipynb"
ROSTER = ("id,name,email\n12345,Ada Lovelace,ada@example.org\n"
          "23456,Élodie Dupré,elodie@example.org\n34567,Grace Hopper,grace@example.org\n"
          "45678,Alan Turing,alan@example.org\n")


def notebook_bytes(nb) -> bytes:
    return json.dumps(nb).encode()


def essay(filled_in: bool) -> bytes:
    return (ESSAY_SOURCE if filled_in else ESSAY_STUDENT).read_bytes()


def zip_of(path: Path, members) -> Path:
    """A zip of ``(name, local time, data)``: MS-DOS times, as both LMS write them."""
    with zipfile.ZipFile(path, "w") as archive:
        for name, when, data in members:
            archive.writestr(zipfile.ZipInfo(name, date_time=when), data)
    return path


def grade(session: str, *args) -> int:
    return cli.main(["grade", session, *map(str, args), "--solutions", str(FIXTURE / "solutions"),
                     "--sandbox", LEVEL, "--jobs", "2", "--timeout", "30",
                     "--timezone", "Europe/Paris"])


def grades(out: Path) -> dict:
    text = (out / "grades.csv").read_text(encoding="utf-8")
    return {row["student"]: row for row in csv.DictReader(io.StringIO(text))}


def fill_sheet(template: Path, scores: dict, target: Path) -> Path:
    """The review sheet's CSV template with the instructor's points and comments."""
    rows = list(csv.DictReader(io.StringIO(template.read_text(encoding="utf-8-sig"))))
    for row in rows:
        if row["student"] in scores:
            row["points"], row["comment"] = scores[row["student"]]
    with target.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return target


@pytest.fixture(scope="module")
def term(tmp_path_factory):
    root = tmp_path_factory.mktemp("term")
    roster = root / "roster.csv"
    roster.write_text(ROSTER, encoding="utf-8")
    book = root / "course.sqlite"
    # Session 1, from Moodle: Élodie handed in twice (the later copy counts), Grace a blank
    # notebook, Alan nothing.
    moodle = zip_of(root / "H00-moodle.zip", [
        ("Ada Lovelace_12345_assignsubmission_file_/fixture.ipynb", (2026, 2, 20, 10, 0, 0),
         notebook_bytes(filled())),
        ("Élodie Dupré_23456_assignsubmission_file_/fixture.ipynb", (2026, 2, 20, 11, 0, 0),
         notebook_bytes(untouched())),
        ("Élodie Dupré_23456_assignsubmission_file_/fixture (1).ipynb", (2026, 2, 20, 12, 0, 0),
         notebook_bytes(filled())),
        ("Grace Hopper_34567_assignsubmission_file_/fixture.ipynb", (2026, 2, 20, 13, 0, 0),
         notebook_bytes(untouched())),
    ])
    h00 = root / "H00"
    assert grade("H00", moodle, "--out", h00, "--roster", roster, "--gradebook", book) == 0
    first_h00 = grades(h00)
    # Grace's corrected notebook comes in a second download; only she is regraded, Ada's
    # changed file is not looked at.
    moodle2 = zip_of(root / "H00-moodle-2.zip", [
        ("Ada Lovelace_12345_assignsubmission_file_/fixture.ipynb", (2026, 2, 25, 10, 0, 0),
         notebook_bytes(untouched())),
        ("Élodie Dupré_23456_assignsubmission_file_/fixture (1).ipynb", (2026, 2, 20, 12, 0, 0),
         notebook_bytes(filled())),
        ("Grace Hopper_34567_assignsubmission_file_/fixture.ipynb", (2026, 2, 25, 13, 0, 0),
         notebook_bytes(filled())),
    ])
    assert grade("H00", moodle2, "--out", h00, "--roster", roster, "--gradebook", book,
                 "--student", "34567", "--force") == 0
    # Session 2, from Canvas (due 2026-03-01 23:59 Paris time, 10% a day up to 50%, refused
    # after 2026-03-05 23:59): Ada resubmitted on time, Élodie is two days late, Grace on
    # time with a blank notebook, Alan after the deadline.
    canvas = zip_of(root / "H98-canvas.zip", [
        ("lovelaceada_12345_67899_essay.ipynb", (2026, 2, 27, 9, 0, 0), essay(False)),
        ("lovelaceada_12345_67900_essay-1.ipynb", (2026, 3, 1, 20, 0, 0), essay(True)),
        ("dupreelodie_LATE_23456_67901_essay.ipynb", (2026, 3, 3, 10, 0, 0), essay(True)),
        ("hoppergrace_34567_67902_essay.ipynb", (2026, 3, 1, 9, 0, 0), essay(False)),
        ("turingalan_LATE_45678_67903_essay.ipynb", (2026, 3, 7, 8, 0, 0), essay(True)),
    ])
    h98 = root / "H98"
    assert grade("H98", canvas, "--out", h98, "--gradebook", book) == 0
    first_h98 = grades(h98)
    sheets = {qid: fill_sheet(h98 / "review" / f"{qid}.csv", scores, root / f"scores-{qid}.csv")
              for qid, scores in {
                  "q2": {"12345": ("3", "clear, with an example"), "23456": ("1", "no example"),
                         "34567": ("0", "no answer")},
                  "q3": {"12345": ("2", "right"), "23456": ("2", "right"),
                         "34567": ("0", "no figure")}}.items()}
    assert cli.main(["review", "import", *map(str, sheets.values()), "--gradebook", str(book),
                     "--who", "the instructor"]) == 0
    assert grade("H98", canvas, "--out", h98, "--gradebook", book) == 0
    after_import = grades(h98)
    assert grade("H98", canvas, "--out", h98, "--gradebook", book, "--force") == 0
    return {"root": root, "book": book, "h00": h00, "h98": h98, "first_h00": first_h00,
            "first_h98": first_h98, "after_import": after_import, "canvas": canvas}


def totals(rows: dict) -> dict:
    return {student: row["total"] for student, row in rows.items()}


def test_the_moodle_session_and_the_regrade_of_one_student(term):
    assert totals(term["first_h00"]) == {"12345": "10", "23456": "10", "34567": "0", "45678": "0"}
    assert "nothing submitted" in term["first_h00"]["45678"]["message"]
    # Only Grace was regraded: Ada keeps the 10 of her first file.
    assert totals(grades(term["h00"])) == {"12345": "10", "23456": "10", "34567": "10",
                                           "45678": "0"}


def test_late_work_costs_what_the_policy_says(term):
    rows = term["first_h98"]
    # 7 points in all. Élodie: 2026-03-03 10:00 is 34 hours after the due date, two days
    # started: 20% of 7 = 1.4. Alan: after the deadline, refused: the whole 7.
    assert {s: r["penalty"] for s, r in rows.items()} == {"12345": "0", "23456": "1.4",
                                                          "34567": "0", "45678": "7"}
    # Before the review, only q1 (2 points) is scored: Élodie 2 - 1.4, Alan 0.
    assert totals(rows) == {"12345": "2", "23456": "0.6", "34567": "0", "45678": "0"}
    page = (term["h98"] / "feedback" / "23456.html").read_text(encoding="utf-8")
    assert "2 days after the due date" in page and "1.4 points" in page
    assert "refused" in (term["h98"] / "feedback" / "45678.html").read_text(encoding="utf-8")


def test_scores_given_by_hand_survive_reruns_and_force(term):
    # Ada 2 + 3 + 2; Élodie 2 + 1 + 2 - 1.4; Grace 0; Alan refused.
    expected = {"12345": "7", "23456": "3.6", "34567": "0", "45678": "0"}
    assert totals(term["after_import"]) == expected
    final = grades(term["h98"])
    assert totals(final) == expected
    assert (final["12345"]["q2"], final["23456"]["q2"], final["23456"]["q3"]) == ("3", "1", "2")
    page = (term["h98"] / "feedback" / "23456.html").read_text(encoding="utf-8")
    assert "no example" in page                                  # the instructor's comment
    assert "Rubric: 3: names the law" in page                    # and the question's rubric


def test_the_review_sheet_shows_each_answer(term):
    page = (term["h98"] / "review" / "q3.html").read_text(encoding="utf-8")
    assert page.count("data:image/png;base64,") >= 3  # Ada's, Élodie's and Alan's figures
    text = (term["h98"] / "review" / "q2.html").read_text(encoding="utf-8")
    assert "Two policies with the same mean reward" in text


def test_the_files_each_lms_imports(term):
    root, book = term["root"], term["book"]
    moodle, canvas = root / "moodle.csv", root / "canvas.csv"
    assert cli.main(["gradebook", str(book), "export", "moodle", "--out", str(moodle)]) == 0
    assert cli.main(["gradebook", str(book), "export", "canvas", "--out", str(canvas),
                     "--canvas-assignment", "H00=111", "--canvas-assignment", "H98=222"]) == 0
    # Alan sent nothing for H00: the roster gave him a row of 0 points ("nothing
    # submitted"), which is exported as his grade (an empty cell would mean "no grade").
    assert moodle.read_text(encoding="utf-8-sig") == (
        "Email address,Full name,H00 fixture,H98 essay\n"
        "ada@example.org,Ada Lovelace,10,7\n"
        "elodie@example.org,Élodie Dupré,10,3.6\n"
        "grace@example.org,Grace Hopper,10,0\n"
        "alan@example.org,Alan Turing,0,0\n")
    assert canvas.read_text(encoding="utf-8") == (
        "Student,ID,SIS User ID,SIS Login ID,Section,H00 fixture (111),H98 essay (222)\n"
        "Points Possible,,,,,10,7\n"
        "Ada Lovelace,12345,,,,10,7\n"
        "Élodie Dupré,23456,,,,10,3.6\n"
        "Grace Hopper,34567,,,,10,0\n"
        "Alan Turing,45678,,,,0,0\n")
