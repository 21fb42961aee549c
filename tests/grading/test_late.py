"""Late work (grader/late.py) and the answers to manual questions (grader/manual.py),
checked against rules computed by hand; and the session format's manual kind."""

from __future__ import annotations

import base64
import datetime as dt
import json
import struct
import zlib

import pytest

from grader import assign, authoring, late, manual
from grading_support import FIXTURE

ESSAY = FIXTURE / "solutions" / "essay.ipynb"
PARIS = "2026-03-01T23:59:00+01:00"


def policy(**fields):
    return late.make_policy({"due": PARIS, **fields})


# --------------------------------------------------------------------------- policies

@pytest.mark.parametrize("fields, words", [
    ({"due": "yesterday"}, "not an ISO 8601 time"),
    ({"due": PARIS, "policy": "sometimes"}, "policy must be one of"),
    ({"due": PARIS, "policy": "penalty"}, "needs per_day > 0"),
    ({"due": PARIS, "policy": "penalty", "per_day": 120}, "between 0 and 100"),
    ({"due": PARIS, "policy": "penalty", "per_day": True}, "between 0 and 100"),
    ({"due": PARIS, "policy": "refuse", "per_day": 10}, "apply to the 'penalty' policy"),
    ({"due": PARIS, "deadline": "2026-03-05T00:00:00+01:00"}, "use the policy 'refuse'"),
    ({"due": PARIS, "policy": "refuse", "deadline": "2026-02-01T00:00:00+01:00"},
     "before the due date"),
    ({"due": PARIS, "timezone": "Mars/Olympus"}, "unknown timezone"),
    ({"due": PARIS, "grace": 5}, "unknown keys ['grace']"),
    ({"policy": "penalty", "per_day": 5}, "needs a due date"),
])
def test_a_bad_policy_is_named(fields, words):
    with pytest.raises(ValueError, match="late policy") as error:
        late.make_policy(fields)
    assert words in str(error.value)


def test_no_due_date_is_no_policy():
    assert late.make_policy(None) is None and late.make_policy({"timezone": "UTC"}) is None


def test_a_time_without_offset_is_read_in_the_policy_zone():
    rule = late.make_policy({"due": "2026-03-01T23:59:00", "timezone": "Europe/Paris"})
    assert rule.due.utcoffset() == dt.timedelta(hours=1)            # winter time in Paris
    summer = late.make_policy({"due": "2026-07-01T23:59:00", "timezone": "Europe/Paris"})
    assert summer.due.utcoffset() == dt.timedelta(hours=2)


# --------------------------------------------------------------------------- assessment

@pytest.mark.parametrize("submitted, days", [
    ("2026-03-01T23:59:00+01:00", 0),            # on the due minute: on time
    ("2026-03-02T00:00:00+01:00", 1),            # one minute late: a day started
    ("2026-03-02T23:59:00+01:00", 1),            # exactly 24 hours late: one day
    ("2026-03-02T23:59:01+01:00", 2),            # one second more: the second day
    ("2026-03-01T22:58:30+00:00", 0),            # another zone, 30 s early
    ("2026-03-01T23:00:30+00:00", 1),            # the same, 90 s late
])
def test_days_late_are_days_started(submitted, days):
    assert late.assess(policy(policy="penalty", per_day=10), submitted, 8).days == days


def test_the_penalty_is_a_share_of_the_session_up_to_the_cap():
    rule = policy(policy="penalty", per_day=15, cap=40)
    # 2 days: 30% of 8 = 2.4; 3 days: 45% capped at 40% = 3.2
    assert late.assess(rule, "2026-03-03T10:00:00+01:00", 8).penalty == pytest.approx(2.4)
    assert late.assess(rule, "2026-03-04T10:00:00+01:00", 8).penalty == pytest.approx(3.2)
    on_time = late.assess(rule, "2026-03-01T10:00:00+01:00", 8)
    assert (on_time.days, on_time.penalty, on_time.message) == (0, 0.0, "")


def test_after_the_deadline_the_work_is_refused():
    rule = policy(policy="penalty", per_day=10, deadline="2026-03-05T23:59:00+01:00")
    before = late.assess(rule, "2026-03-05T23:00:00+01:00", 7)
    after = late.assess(rule, "2026-03-06T00:00:00+01:00", 7)
    assert (before.refused, before.penalty) == (False, pytest.approx(2.8))   # 4 days: 40%
    assert (after.refused, after.penalty) == (True, 7.0) and "refused" in after.message
    refuse = policy(policy="refuse")                                         # deadline = due
    assert late.assess(refuse, "2026-03-02T00:00:00+01:00", 7).refused


def test_policy_none_reports_without_penalty_and_unknown_times_warn():
    said = late.assess(policy(), "2026-03-03T00:00:00+01:00", 7)
    assert (said.days, said.penalty) == (2, 0.0) and "no penalty" in said.message
    unknown = late.assess(policy(policy="penalty", per_day=10), "", 7)
    assert unknown.penalty == 0 and "unknown" in unknown.message
    garbled = late.assess(policy(policy="penalty", per_day=10), "not a time", 7)
    assert garbled.penalty == 0 and "unknown" in garbled.message
    from_file = late.assess(policy(policy="penalty", per_day=10), "2026-03-03T00:00:00+01:00",
                            7, source="file")
    assert "the file's" in from_file.message and from_file.source == "file"
    assert late.apply({"questions": {}}, from_file)["late"]["source"] == "file"
    assert unknown.source == "lms"


def test_apply_keeps_the_scores_and_floors_the_total():
    row = {"questions": {"q1": {"points": 1.0}, "q2": {"points": 0.5}}, "total": 1.5}
    rule = policy(policy="penalty", per_day=50)
    after = late.apply(row, late.assess(rule, "2026-03-02T12:00:00+01:00", 4))
    assert (after["penalty"], after["total"]) == (2.0, 0.0)       # 50% of 4 > 1.5 earned
    assert after["questions"] == row["questions"] and row["total"] == 1.5


# --------------------------------------------------------------------------- manual answers

def png(width: int = 2) -> bytes:
    """A real (tiny) PNG image."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data))
    raw = b"".join(b"\0" + b"\xff\x00\x00" * width for _ in range(2))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, 2, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def cell(outputs, **fields):
    return {"cell_type": "code", "id": "c", "metadata": {"grader": {"id": "q3"}},
            "source": "draw()", "outputs": outputs, **fields}


def test_a_figure_and_text_are_read_from_a_code_cell():
    good = base64.b64encode(png()).decode()
    outputs = [{"output_type": "stream", "name": "stdout", "text": ["done\n"]},
               {"output_type": "display_data", "data": {"image/png": good, "text/plain": "<Fig>"}},
               {"output_type": "execute_result", "data": {"text/plain": "42"}}]
    answer = manual.answer_of({"cells": [cell(outputs)]}, "q3")
    assert answer["cell_type"] == "code" and answer["source"] == "draw()"
    assert answer["images"] == [{"mime": "image/png", "data": good}]
    assert answer["text"] == "done\n\n42"


@pytest.mark.parametrize("data", [
    base64.b64encode(b"GIF89a not a png").decode(),          # wrong signature
    "!!! not base64 !!!",                                    # does not decode
    base64.b64encode(b"\x89PNG\r\n\x1a\n" + b"0" * (3 * 2**20)).decode(),   # over the cap
    ["not", 7, None],                                        # not text
])
def test_what_is_not_a_real_image_is_dropped(data):
    outputs = [{"output_type": "display_data", "data": {"image/png": data}}]
    assert manual.answer_of({"cells": [cell(outputs)]}, "q3")["images"] == []


def test_odd_notebooks_never_raise():
    for nb in ({}, {"cells": "x"}, {"cells": [None, 3, {"metadata": None}]},
               {"cells": [cell("not a list")]}, {"cells": [cell([None, {"data": 5}])]}):
        answer = manual.answer_of(nb, "q3")
        assert answer.get("missing") or answer["images"] == []
    # found by cell id when the grader metadata was removed
    plain = {"cells": [{"cell_type": "markdown", "id": "q2", "metadata": {}, "source": ["my ", "text"]}]}
    assert manual.answer_of(plain, "q2")["source"] == "my text"
    assert manual.answer_of(plain, "q9") == {"missing": True}


# --------------------------------------------------------------------------- session format

def essay() -> dict:
    return json.loads(ESSAY.read_text(encoding="utf-8"))


def test_the_essay_session_has_manual_questions_and_a_policy():
    session = authoring.load_session(ESSAY)
    assert [(q.id, q.kind, q.automatic) for q in session.questions] == [
        ("q1", "value", True), ("q2", "manual", False), ("q3", "manual", False)]
    assert session.max_points == 7 and [q.id for q in session.automatic_questions] == ["q1"]
    assert session.question("q2").rubric.startswith("3: names the law")
    assert late.make_policy(session.late).per_day == 10


def edited(change) -> dict:
    nb = essay()
    change(nb)
    return nb


def meta(nb, cell_id):
    return next(c for c in nb["cells"] if c["id"] == cell_id)["metadata"]["grader"]


@pytest.mark.parametrize("change, words", [
    (lambda nb: meta(nb, "q2-source").pop("rubric"), "needs a 'rubric'"),
    (lambda nb: meta(nb, "q2-source").update(rubric="  "), "needs a 'rubric'"),
    (lambda nb: meta(nb, "q2-source").update(name="answer"), "unknown keys ['name']"),
    (lambda nb: meta(nb, "q2-source").update(points=0), "'points' must be a positive"),
    (lambda nb: meta(nb, "q2-source").update(kind="value"), "only a manual question"),
    (lambda nb: nb["metadata"]["course"].update(late={"due": "soon"}), "late policy"),
    (lambda nb: nb["metadata"]["course"].update(late="tomorrow"), "course.late must be a dict"),
])
def test_a_bad_manual_question_or_policy_is_named(change, words):
    import nbformat

    nb = nbformat.reads(json.dumps(edited(change)), as_version=4)
    with pytest.raises(ValueError) as error:
        authoring.parse_session(nb)
    assert words in str(error.value)


def test_the_student_version_of_a_manual_question():
    student = assign.student_notebook(authoring.load_session(ESSAY))
    cells = {c["id"]: c for c in student.cells}
    assert cells["q2"].cell_type == "markdown" and "graded by hand, 3 points" in cells["q2"].source
    assert "Two policies" not in json.dumps(student)                # the model answer stays out
    assert "bar(" not in cells["q3"].source and "display(Image" in cells["q3"].source
    assert "q2-check" not in cells and "q3-check" not in cells and "q1-check" in cells
    assert cells["q2"].metadata["grader"] == {"id": "q2", "kind": "manual", "points": 3}
    specs = assign.public_specs(authoring.load_session(ESSAY))
    assert [s["id"] for s in specs] == ["q1"]


def test_answers_are_cleaned_with_their_lines_and_whole_images():
    big = base64.b64encode(png(width=300_000 // 3)).decode()      # over the 2000-char text cap
    answers = {"q2": {"cell_type": "markdown", "source": "line 1\r\nline\u2028two \x1b[31mred\x07",
                      "text": "", "images": []},
               "q3": {"cell_type": "code", "source": "", "text": "a\tb",
                      "images": [{"mime": "image/png", "data": big},
                                 {"mime": "image/png", "data": base64.b64encode(b"GIF8").decode()},
                                 {"mime": "text/html", "data": "<script>"}, "junk"]},
               "q4": "not an answer", "q5": {"cell_type": "raw"}}
    clean = manual.clean_answers(answers)
    assert clean["q2"]["source"] == "line 1\nline\ntwo ?[31mred?"
    assert clean["q3"]["text"] == "a b" and clean["q3"]["images"] == [{"mime": "image/png", "data": big}]
    assert clean["q4"] == clean["q5"] == {"missing": True}
    assert manual.clean_answers("nonsense") == {}
