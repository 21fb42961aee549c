"""Review sheets of the questions graded by hand (grader.review): pages, CSV, import, CLI.

Fast: no kernel runs. The session and the result rows are built by hand (a session with
questions of kind "manual", their rubric, and rows with "answers"), hostile ones included.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import zlib
from html.parser import HTMLParser
from types import SimpleNamespace

import pytest

from grader import authoring, manual, review, review_sheet
from grader.gradebook import Gradebook
from grader.review import Score, import_scores, main_review, read_scores
from grader.review_sheet import write_review_sheets


def question(qid, kind, points, rubric=None):
    return SimpleNamespace(id=qid, kind=kind, points=points, rubric=rubric)


RUBRIC = "Full marks: names <b>both</b> risks.\nHalf: names one & explains it."
SESSION = SimpleNamespace(
    session_id="H09", name="essay",
    questions=(question("q1", "value", 2), question("q7", "manual", 3, RUBRIC),
               question("q8", "manual", 2)),
    max_points=7)
SESSION.ids = tuple(q.id for q in SESSION.questions)
MAXIMA = {"q1": 2, "q7": 3, "q8": 2}


def png_bytes() -> bytes:
    """A genuine 1x1 PNG."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", 1, 1, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(b"\x00\xff\x00\x00")) + chunk(b"IEND", b""))


PNG = png_bytes()
B64 = base64.b64encode(PNG).decode("ascii")


def answer(source, cell_type="markdown", text="", images=()):
    return {"cell_type": cell_type, "source": source, "text": text, "images": list(images)}


def row(student, answers=None, *, status="ok", **extra):
    """A result row as grader.batch writes it (q1 automatic, q7 and q8 at 0 until scored)."""
    out = {"schema": 2, "student": student, "session": "H09", "job_key": f"key-{student}",
           "status": status, "message": "", "isolation": "none",
           "questions": {q: {"points": 2.0 if q == "q1" else 0.0, "max": m, "message": "ok"}
                         for q, m in MAXIMA.items()},
           "total": 2.0, "max": 7, "seconds": 1.0, "attempts": 1}
    if answers is not None:
        out["answers"] = answers
    out.update(extra)
    return out


HOSTILE_SOURCE = "<script>alert(1)</script>\n</pre><script>document.title='x'</script>" \
                 "<img src=x onerror=alert(2)>"
FAKE_PNG = base64.b64encode(b"GIF89a" + b"\x00" * 40).decode("ascii")
SVG = base64.b64encode(b"<svg xmlns='http://www.w3.org/2000/svg' onload='alert(3)'/>").decode()


def rows() -> list:
    return [
        row("mallory", {"q7": answer(HOSTILE_SOURCE, "code", text="=cmd|' /C calc'!A0",
                                     images=[{"mime": "image/png", "data": FAKE_PNG},
                                             {"mime": "image/svg+xml", "data": SVG},
                                             {"mime": "image/png", "data": "!!not base64!!"},
                                             {"mime": "image/png", "data": 123},
                                             {"mime": "image/png", "data": B64}]),
                        "q8": answer("x", images=[{"mime": ["image/png"], "data": B64},
                                                  "not a dict",
                                                  {"mime": "image/jpeg", "data": B64},
                                                  {"mime": "image/png",
                                                   "data": B64[:8] + "!!" + B64[8:]}])}),
        row("alice", {"q7": answer("Because <b>risk</b>\nsecond line\r\nthird"),
                      "q8": answer("plot(x)", "code", text="done\n", images=[
                          {"mime": "image/png", "data": B64[:20] + "\n" + B64[20:]}])}),
        row("huge", {"q7": answer("x" * 50_000_000), "q8": answer("y\n" * 100_000)}),
        row("nondict", {"q7": "just a string", "q8": ["a", "list"]}),
        row("missing", {"q7": {"missing": True}}),
        row("bob", status="invalid", message="the notebook could not be read"),
        row("=SUM(A1)", {"q7": answer("fine"), "q8": answer("fine")}),
        row("zed", {"q7": answer("another session")}, session="H01"),
        None, "junk", {"status": "ok"},
    ]


NAMES = {"alice": "Alice Martin", "bob": 'Bob, "the" Builder', "mallory": "=evil()"}


@pytest.fixture(scope="module")
def sheets(tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    written = write_review_sheets(SESSION, rows(), out, names=NAMES)
    return out, written


class Page(HTMLParser):
    """Every element of a page with its attributes, the scripts' text, and the shown text."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.elements: list[tuple[str, dict]] = []
        self.scripts: list[str] = []
        self.text: list[str] = []
        self._in_script = False
        self.feed(text)
        self.close()

    def handle_starttag(self, tag, attrs):
        self.elements.append((tag, dict(attrs)))
        self._in_script = tag == "script"
        if tag == "script":
            self.scripts.append("")

    def handle_endtag(self, tag):
        if tag == "script":
            self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            self.scripts[-1] += data
        else:
            self.text.append(data)

    def tags(self, name: str) -> list[dict]:
        return [attrs for tag, attrs in self.elements if tag == name]

    @property
    def shown(self) -> str:
        return "".join(self.text)


def page(out, qid) -> Page:
    return Page((out / "review" / f"{qid}.html").read_text(encoding="utf-8"))


# --------------------------------------------------------------------------- the pages

def test_one_page_and_one_csv_per_manual_question(sheets):
    out, written = sheets
    folder = out / "review"
    assert written == [folder / "q7.html", folder / "q7.csv", folder / "q8.html", folder / "q8.csv"]
    assert sorted(p.name for p in folder.iterdir()) == ["q7.csv", "q7.html", "q8.csv", "q8.html"]


def test_no_manual_question_writes_nothing(tmp_path, session):
    assert write_review_sheets(session, [row("alice")], tmp_path) == []
    assert not (tmp_path / "review").exists()


@pytest.mark.parametrize("qid", ["q7", "q8"])
def test_the_only_script_is_the_pages_own(sheets, qid):
    parsed = page(sheets[0], qid)
    assert parsed.scripts == [review_sheet._SCRIPT]
    for tag, attrs in parsed.elements:
        assert tag in {"html", "head", "meta", "title", "style", "body", "h1", "h2", "div", "p",
                       "pre", "code", "button", "span", "section", "label", "input", "textarea",
                       "img", "script"}, tag
        assert not any(name.startswith("on") for name in attrs), (tag, attrs)
        assert "href" not in attrs and "srcdoc" not in attrs
        if "src" in attrs:
            assert attrs["src"].startswith(("data:image/png;base64,", "data:image/jpeg;base64,"))
    policy = [a["content"] for a in parsed.tags("meta") if a.get("http-equiv")]
    assert policy and "default-src 'none'" in policy[0] and review_sheet._SCRIPT_HASH in policy[0]


def test_student_markup_is_shown_as_text(sheets):
    parsed = page(sheets[0], "q7")
    assert "<script>alert(1)</script>" in parsed.shown
    assert "<img src=x onerror=alert(2)>" in parsed.shown
    assert "=cmd|' /C calc'!A0" in parsed.shown


def test_line_breaks_are_kept_and_the_rubric_is_on_top(sheets):
    parsed = page(sheets[0], "q7")
    shown = parsed.shown
    assert "Because <b>risk</b>\nsecond line\nthird" in shown
    assert RUBRIC in shown
    assert shown.index(RUBRIC) < shown.index("Because")
    assert "the session gives no rubric" in page(sheets[0], "q8").shown


def test_real_png_embedded_and_everything_else_not_shown(sheets):
    out, _ = sheets
    q8 = page(out, "q8")
    images = q8.tags("img")
    assert len(images) == 1  # alice's (its base64 had a line break)
    assert base64.b64decode(images[0]["src"].split(",", 1)[1]) == PNG
    for reason in ("not a PNG or JPEG image", "not an image", "not a JPEG image",
                   "broken image data"):
        assert f"[image not shown: {reason}]" in q8.shown
    q7 = page(out, "q7")
    assert q7.tags("img") == []  # mallory's genuine PNG is her fifth image: over the limit
    for reason in ("not a PNG image", "not a PNG or JPEG image", "broken image data",
                   "no image data"):
        assert f"[image not shown: {reason}]" in q7.shown
    assert "1 more images than the 4 shown" in q7.shown


def test_a_page_holds_a_bounded_weight_of_images(tmp_path, monkeypatch):
    monkeypatch.setattr(review_sheet, "MAX_PAGE_IMAGE_BYTES", len(PNG) + 1)
    figure = {"mime": "image/png", "data": B64}
    write_review_sheets(SESSION, [row(s, {"q7": answer("", "code", images=[figure])})
                                  for s in ("a", "b")], tmp_path)
    parsed = page(tmp_path, "q7")
    assert len(parsed.tags("img")) == 1
    assert "[image not shown: the page holds too many images already]" in parsed.shown


def test_a_too_large_image_is_not_shown(tmp_path, monkeypatch):
    monkeypatch.setattr(manual, "MAX_IMAGE_BYTES", len(PNG) - 1)
    figure = {"mime": "image/png", "data": B64}
    write_review_sheets(SESSION, [row("a", {"q7": answer("", "code", images=[figure])})], tmp_path)
    parsed = page(tmp_path, "q7")
    assert parsed.tags("img") == [] and "[image not shown: too large]" in parsed.shown


def test_huge_answers_are_cut(sheets):
    out, _ = sheets
    text = (out / "review" / "q7.html").read_text(encoding="utf-8")
    assert len(text) < 500_000
    assert "[cut: 50,000,000 characters in all" in text
    q8 = (out / "review" / "q8.html").read_text(encoding="utf-8")
    assert f"at most {review_sheet.MAX_LINES} lines are shown" in q8
    assert "y\n" * (review_sheet.MAX_LINES - 1) + "y</pre>" in q8 and "y\n" * review_sheet.MAX_LINES not in q8


def test_odd_answers_are_said(sheets):
    shown = page(sheets[0], "q7").shown
    assert "[the answer could not be read]" in shown
    assert "no answer: the notebook has no cell for question q7" in shown
    assert "no answer (status: invalid" in shown
    assert "the notebook could not be read" in shown
    assert "no answer: the notebook has no cell for question q8" in page(sheets[0], "q8").shown


def test_score_boxes_for_every_student_sorted(sheets):
    parsed = page(sheets[0], "q7")
    sections = parsed.tags("section")
    assert [s["data-student"] for s in sections] == ["'=SUM(A1)", "alice", "bob", "huge",
                                                       "mallory", "missing", "nondict"]
    assert [s["data-name"] for s in sections][:3] == ["", "Alice Martin", 'Bob, "the" Builder']
    inputs = parsed.tags("input")
    assert len(inputs) == 7 and len(parsed.tags("textarea")) == 7
    assert all(i == {"type": "number", "class": "points", "min": "0", "max": "3", "step": "any",
                     "value": ""} for i in inputs)
    sheet = [a for a in parsed.tags("div") if a.get("id") == "sheet"][0]
    assert (sheet["data-session"], sheet["data-question"], sheet["data-max"], sheet["data-file"]) \
        == ("H09", "q7", "3", "H09-q7-scores.csv")


# --------------------------------------------------------------------------- the CSV template

def test_csv_template_exact(sheets):
    text = (sheets[0] / "review" / "q7.csv").read_text(encoding="utf-8")
    assert text == ("session,question,student,name,points,max,comment\n"
                    "H09,q7,'=SUM(A1),,,3,\n"
                    "H09,q7,alice,Alice Martin,,3,\n"
                    'H09,q7,bob,"Bob, ""the"" Builder",,3,\n'
                    "H09,q7,huge,,,3,\n"
                    "H09,q7,mallory,'=evil(),,3,\n"
                    "H09,q7,missing,,,3,\n"
                    "H09,q7,nondict,,,3,\n")
    assert (sheets[0] / "review" / "q8.csv").read_text(encoding="utf-8").splitlines()[1] \
        == "H09,q8,'=SUM(A1),,,2,"


def test_template_reads_back_unscored(sheets):
    scores = read_scores(sheets[0] / "review" / "q7.csv", SESSION)
    assert [s.student for s in scores] == ["=SUM(A1)", "alice", "bob", "huge", "mallory",
                                           "missing", "nondict"]
    assert all(s.points is None and s.session == "H09" and s.question == "q7" for s in scores)


def test_rewriting_keeps_what_was_filled(tmp_path):
    write_review_sheets(SESSION, [row("alice", {}), row("bob", {})], tmp_path)
    sheet = tmp_path / "review" / "q7.csv"
    sheet.write_text("session,question,student,name,points,max,comment\n"
                     "H09,q7,alice,Alice M.,2.5,3,'-1 for units\n"
                     "H09,q7,bob,,,3,\n"
                     "H09,q7,gone,,1,3,left the course\n", encoding="utf-8")
    write_review_sheets(SESSION, [row("alice", {}), row("bob", {}), row("carol", {})], tmp_path,
                        names={"bob": "Bob"})
    assert sheet.read_text(encoding="utf-8") == (
        "session,question,student,name,points,max,comment\n"
        "H09,q7,alice,Alice M.,2.5,3,'-1 for units\n"
        "H09,q7,bob,Bob,,3,\n"
        "H09,q7,carol,,,3,\n"
        "H09,q7,gone,,1,3,left the course\n")
    parsed = page(tmp_path, "q7")
    assert [i["value"] for i in parsed.tags("input")] == ["2.5", "", ""]
    assert "-1 for units" in parsed.shown


def test_rewriting_never_replaces_an_unreadable_csv(tmp_path):
    sheet = tmp_path / "review" / "q7.csv"
    sheet.parent.mkdir()
    sheet.write_bytes(b"student;points\nalice;\xe9\n")
    problems: list[str] = []
    written = write_review_sheets(SESSION, [row("alice", {})], tmp_path, problems=problems)
    assert sheet.read_bytes() == b"student;points\nalice;\xe9\n"
    assert sheet not in written and tmp_path / "review" / "q7.html" in written
    assert len(problems) == 1 and "q7.csv was kept" in problems[0]


# --------------------------------------------------------------------------- read_scores

HEADER = "session,question,student,name,points,max,comment\n"


def write_csv(tmp_path, text: str, name="scores.csv", encoding="utf-8"):
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


def test_read_scores_tolerates_spreadsheets(tmp_path):
    text = ("\ufeffSession;Question;Student;Name;Points;Max;Comment\r\n"
            "H09;q7;alice;\"Martin; Alice\";2,5;3;\"good; \"\"clear\"\"\r\nsecond line\"\r\n"
            "H09;q7;'=SUM(A1);;;3;\r\n"
            ";;;;;;\r\n"
            "H09;q7;bob;;3;3;'-1 then +1\r\n")
    scores = read_scores(write_csv(tmp_path, text), SESSION)
    assert scores == [Score("H09", "q7", "alice", 2.5, 'good; "clear" second line'),
                      Score("H09", "q7", "=SUM(A1)", None, ""),
                      Score("H09", "q7", "bob", 3.0, "-1 then +1")]
    assert scores[2].where.endswith("scores.csv: line 6")


def test_read_scores_columns_in_any_order_and_short_rows(tmp_path):
    path = write_csv(tmp_path, "student,points,comment,max,name,question,session,extra\n"
                               "alice,1e0,,3,,q7,H09\n")
    assert read_scores(path) == [Score("H09", "q7", "alice", 1.0, "")]


BAD = [
    ("session,question,student,points,max\nH09,q7,alice,1,3\n", 1,
     "missing columns: name, comment"),
    ("", 1, "empty file"),
    (HEADER + "H09,q7,alice,,abc,3,\n", 2, "points 'abc' is not a number"),
    (HEADER + "H09,q7,alice,,nan,3,\n", 2, "points 'nan' is not a number"),
    (HEADER + "H09,q7,alice,,-1,3,\n", 2, "points -1 is negative"),
    (HEADER + "H09,q7,alice,,3.5,3,\n", 2, "points 3.5 is above the maximum 3"),
    (HEADER + "H09,q7,alice,,1,3,\nH09,q7,bob,,,3,\nH09,q7,alice,,2,3,\n", 4,
     r"student 'alice' appears twice for H09 q7 \(lines 2 and 4\)"),
    (HEADER + "H09,q9,alice,,1,3,\n", 2, r"session H09 has no question 'q9' \(its questions "
                                        r"graded by hand: q7, q8\)"),
    (HEADER + "H09,q1,alice,,1,2,\n", 2, "question q1 is not graded by hand"),
    (HEADER + "H08,q7,alice,,1,3,\n", 2, "session 'H08', not H09"),
    (HEADER + "H09,q7,alice,,1,5,\n", 2, "max is 5, but question q7 has 3 points"),
    (HEADER + "H09,q7,alice,,1,3,fine,extra\n", 2, "8 cells, more than the 7 columns"),
    (HEADER + "H09,q7,,,1,3,\n", 2, "no student"),
    (HEADER + "H09,q7,alice,,1,3,\"open\n", 2, "not valid CSV"),
]


@pytest.mark.parametrize("text, line, message", BAD)
def test_read_scores_names_file_line_and_problem(tmp_path, text, line, message):
    path = write_csv(tmp_path, text)
    with pytest.raises(ValueError, match=f"scores.csv: line {line}: {message}"):
        read_scores(path, SESSION)


def test_read_scores_without_session_checks_its_own_max(tmp_path):
    path = write_csv(tmp_path, HEADER + "H08,anything,alice,,4,3,\nH08,q1,bob,,2,,\n")
    with pytest.raises(ValueError, match="line 2: points 4 is above the maximum 3") as info:
        read_scores(path)
    assert "line 3" not in str(info.value)
    assert read_scores(write_csv(tmp_path, HEADER + "H08,q1,bob,,2,,\n"))[0].points == 2.0


def test_read_scores_lists_every_problem(tmp_path):
    path = write_csv(tmp_path, HEADER + "H09,q7,a,,x,3,\nH09,q7,b,,9,3,\nH09,q7,c,,1,3,\n")
    with pytest.raises(ValueError) as info:
        read_scores(path, SESSION)
    lines = str(info.value).splitlines()
    assert len(lines) == 2 and "line 2" in lines[0] and "line 3" in lines[1]


def test_read_scores_refuses_other_encodings(tmp_path):
    path = write_csv(tmp_path, HEADER + "H09,q7,jos\u00e9,,1,3,\n", encoding="latin-1")
    with pytest.raises(ValueError, match="scores.csv: not UTF-8 text"):
        read_scores(path)


# --------------------------------------------------------------------------- import

def record(db, batch=None):
    with Gradebook.open(db) as book:
        book.record_batch("H09", batch or [row(s, {}) for s in ("alice", "bob", "carol")])


def table(db) -> dict:
    with Gradebook.open(db) as book:
        return {r.student: (r.points["q7"], r.points["q8"], r.manual)
                for r in book.session_table("H09")}


def manual_history(db) -> list:
    with Gradebook.open(db) as book:
        return [(e.who, e.why, e.student, e.question, e.new_points)
                for e in book.history() if e.action == "manual"]


def filled_q7(tmp_path, name="q7.csv"):
    return write_csv(tmp_path, HEADER + "H09,q7,alice,Alice,2.5,3,clear but no units\n"
                                        "H09,q7,bob,,3,3,\nH09,q7,carol,,,3,\n", name)


def test_import_gives_manual_points(tmp_path):
    db = tmp_path / "g.db"
    record(db)
    summary = import_scores(db, [filled_q7(tmp_path)], who="prof", session=SESSION)
    assert summary == review.ImportSummary(applied=2, unchanged=0, skipped_empty=1)
    assert table(db) == {"alice": (2.5, 0.0, ("q7",)), "bob": (3.0, 0.0, ("q7",)),
                         "carol": (0.0, 0.0, ())}
    assert manual_history(db) == [("prof", "clear but no units", "alice", "q7", 2.5),
                                  ("prof", "review sheet q7.csv", "bob", "q7", 3.0)]


def test_reimport_changes_nothing_and_a_regrade_keeps_the_points(tmp_path):
    db = tmp_path / "g.db"
    record(db)
    sheet = filled_q7(tmp_path)
    import_scores(db, [sheet], who="prof")
    before = (table(db), manual_history(db))
    again = import_scores(db, [sheet], who="prof")
    assert again == review.ImportSummary(applied=0, unchanged=2, skipped_empty=1)
    assert (table(db), manual_history(db)) == before
    record(db, [row(s, {}, job_key="forced") for s in ("alice", "bob", "carol")])
    assert table(db) == before[0]


def test_the_same_score_in_two_files_is_fine_another_is_not(tmp_path):
    db = tmp_path / "g.db"
    record(db)
    one, two = filled_q7(tmp_path, "a.csv"), filled_q7(tmp_path, "b.csv")
    assert import_scores(db, [one, two], who="prof").applied == 2
    three = write_csv(tmp_path, HEADER + "H09,q7,alice,,1,3,\n", "c.csv")
    with pytest.raises(ValueError, match=r"c.csv: line 2: student 'alice' has another score "
                                         r"for H09 q7 in .*a.csv: line 2"):
        import_scores(db, [one, three], who="prof")


@pytest.mark.parametrize("bad, message", [
    (HEADER + "H09,q8,alice,,1,2,\nH09,q8,bob,,x,2,\n", "bad.csv: line 3: points 'x' is not"),
    (HEADER + "H09,q8,dave,,1,2,\n", "bad.csv: line 2: student 'dave' is not in the gradebook"),
    (HEADER + "H10,q8,alice,,1,2,\n", "session 'H10' is not in the gradebook"),
    (HEADER + "H09,q9,alice,,1,2,\n", "the gradebook has no question 'q9'"),
    (HEADER + "H09,q8,alice,,2.5,,\n", "points 2.5 is above the 2 points of H09 q8 in the gradebook"),
])
def test_an_invalid_file_applies_nothing(tmp_path, bad, message):
    db = tmp_path / "g.db"
    record(db)
    before = (table(db), manual_history(db))
    with pytest.raises(ValueError, match=message) as info:
        import_scores(db, [filled_q7(tmp_path), write_csv(tmp_path, bad, "bad.csv")], who="prof")
    assert str(info.value).endswith("nothing was imported")
    assert (table(db), manual_history(db)) == before


@pytest.mark.skipif(not hasattr(Gradebook, "set_manual_many"), reason="no bulk method")
def test_an_import_is_one_bulk_change(tmp_path, monkeypatch):
    db = tmp_path / "g.db"
    record(db)
    calls = []
    bulk = Gradebook.set_manual_many
    monkeypatch.setattr(Gradebook, "set_manual_many",
                        lambda self, entries, **kw: calls.append(list(entries)) or bulk(
                            self, calls[-1], **kw))
    monkeypatch.setattr(Gradebook, "set_manual", None)  # never called one by one
    assert import_scores(db, [filled_q7(tmp_path)], who="prof").applied == 2
    assert calls == [[("alice", "H09", "q7", 2.5, "clear but no units"),
                      ("bob", "H09", "q7", 3.0, "review sheet q7.csv")]]


def test_files_are_read_before_the_gradebook_is_opened(tmp_path):
    bad = write_csv(tmp_path, HEADER + "H09,q7,alice,,x,3,\n", "bad.csv")
    with pytest.raises(ValueError, match="bad.csv: line 2: points 'x' is not a number"):
        import_scores(tmp_path / "g.db", [bad], who="prof")
    assert not (tmp_path / "g.db").exists()


def test_import_needs_who(tmp_path):
    db = tmp_path / "g.db"
    record(db)
    with pytest.raises(ValueError, match="who scored"):
        import_scores(db, [filled_q7(tmp_path)], who=" \t ")
    assert manual_history(db) == []


# --------------------------------------------------------------------------- command line

@pytest.fixture
def batch_out(tmp_path, monkeypatch):
    """A batch output folder with results/*.json, and authoring reading SESSION."""
    out = tmp_path / "out"
    (out / "results").mkdir(parents=True)
    for item in rows()[:7]:
        (out / "results" / f"{item['student']}.json").write_text(json.dumps(item), encoding="utf-8")
    (out / "results" / "broken.json").write_text("{", encoding="utf-8")
    source = tmp_path / "essay.ipynb"
    source.write_text("{}", encoding="utf-8")
    monkeypatch.setattr(authoring, "load_session",
                        lambda path: SESSION if str(path) == str(source) else
                        (_ for _ in ()).throw(ValueError(f"{path}: cannot read")))
    return out, source


def test_cli_sheet(batch_out, capsys):
    out, source = batch_out
    assert main_review(["sheet", str(out), str(source)]) == 0
    captured = capsys.readouterr()
    assert "warning: skipped broken.json" in captured.err
    assert f"wrote {out / 'review' / 'q7.html'}" in captured.out
    assert (out / "review" / "q7.csv").read_text(encoding="utf-8").count("\n") == 8


def test_cli_sheet_usage_errors(batch_out, tmp_path, capsys, session, monkeypatch):
    out, source = batch_out
    assert main_review(["sheet", str(tmp_path / "nowhere"), str(source)]) == 2
    assert "error: " in capsys.readouterr().err
    assert main_review(["sheet", str(out), str(tmp_path / "other.ipynb")]) == 2
    assert "error: " in capsys.readouterr().err
    monkeypatch.setattr(authoring, "load_session", lambda path: session)  # no manual question
    assert main_review(["sheet", str(out), str(source)]) == 2
    assert "has no question graded by hand" in capsys.readouterr().err
    assert main_review(["sheet"]) == 2
    assert main_review(["--help"]) == 0


def test_cli_import(tmp_path, capsys):
    db = tmp_path / "g.db"
    record(db)
    sheet = filled_q7(tmp_path)
    args = ["import", str(sheet), "--gradebook", str(db), "--who", "prof", "--session", "H09"]
    assert main_review(args) == 0
    assert "2 changed, 0 unchanged, 1 not scored yet" in capsys.readouterr().out
    assert main_review(args) == 0
    assert "0 changed, 2 unchanged" in capsys.readouterr().out
    assert table(db)["alice"] == (2.5, 0.0, ("q7",))


def test_cli_import_failures(tmp_path, capsys):
    db = tmp_path / "g.db"
    record(db)
    bad = write_csv(tmp_path, HEADER + "H09,q7,alice,,7,3,\n", "bad.csv")
    assert main_review(["import", str(bad), "--gradebook", str(db), "--who", "prof"]) == 1
    err = capsys.readouterr().err
    assert "error: " in err and "bad.csv: line 2: points 7 is above the maximum 3" in err
    assert "nothing was imported" in err
    other = filled_q7(tmp_path)
    assert main_review(["import", str(other), "--gradebook", str(db), "--who", "prof",
                        "--session", "H01"]) == 1
    assert "session 'H09', not H01" in capsys.readouterr().err
    assert main_review(["import", str(other), "--gradebook", str(tmp_path / "none.db"),
                        "--who", "prof"]) == 2
    assert "error: no gradebook" in capsys.readouterr().err
    assert not (tmp_path / "none.db").exists()
    assert main_review(["import", str(tmp_path / "absent.csv"), "--gradebook", str(db),
                        "--who", "prof"]) == 2
    assert "error: no such scores file" in capsys.readouterr().err
    assert main_review(["import", str(other), "--gradebook", str(db)]) == 2  # no --who
    assert manual_history(db) == []


# --------------------------------------------------------------------------- in a browser

def test_page_downloads_the_scores_in_a_browser(sheets, tmp_path):
    """Opened from disk in Chromium: nothing of a student runs, the scores download as CSV."""
    chromium = "/usr/bin/chromium"
    if not os.access(chromium, os.X_OK):
        pytest.skip(f"needs {chromium}")
    sync_api = pytest.importorskip("playwright.sync_api")
    out, _ = sheets
    url = (out / "review" / "q7.html").as_uri()
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium,
                                             args=["--no-sandbox", "--disable-gpu"])
        try:
            context = browser.new_context(accept_downloads=True)
            page_ = context.new_page()
            dialogs, errors = [], []
            page_.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
            page_.on("pageerror", lambda e: errors.append(str(e)))
            page_.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page_.goto(url)
            assert page_.title().startswith("Session H09 (essay): question q7")
            assert page_.text_content("#status") == "0 of 7 scored"

            def download() -> str:
                with page_.expect_download() as info:
                    page_.click("#download")
                target = tmp_path / info.value.suggested_filename
                info.value.save_as(target)
                return target

            untouched = download()
            assert untouched.name == "H09-q7-scores.csv"
            assert untouched.read_bytes() == (out / "review" / "q7.csv").read_bytes()
            section = 'section[data-student="alice"]'
            page_.fill(f"{section} input.points", "2.5")
            page_.fill(f"{section} textarea.comment", '=clear, "mostly"\nno units')
            page_.fill('section[data-student="bob"] input.points', "9")
            assert "1 invalid" in page_.text_content("#status")
            with pytest.raises(sync_api.TimeoutError):
                with page_.expect_download(timeout=1500):
                    page_.click("#download")
            page_.fill('section[data-student="bob"] input.points', "0")
            filled = download()
            assert "alice,Alice Martin,2.5,3,\"'=clear, \"\"mostly\"\"\nno units\"\n" \
                in filled.read_text(encoding="utf-8")
            scores = {s.student: s for s in read_scores(filled, SESSION)}
            assert page_.text_content("#status") == "2 of 7 scored"
            assert scores["alice"] == Score("H09", "q7", "alice", 2.5, '=clear, "mostly" no units')
            assert scores["bob"].points == 0.0 and scores["=SUM(A1)"].points is None
            assert page_.evaluate("document.title").startswith("Session H09")
            page_.goto((out / "review" / "q8.html").as_uri())
            assert page_.evaluate("[...document.images].map(i => i.naturalWidth)") == [1]
            assert dialogs == [] and errors == []
        finally:
            browser.close()
