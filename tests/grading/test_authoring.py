"""Parsing a session source: questions, hidden calls, markers, and clear errors."""

import hashlib
import json
import shutil
from pathlib import Path

import nbformat
import pytest
from nbformat import v4

from grader.authoring import (
    DEFAULT_TOLERANCE,
    FUNCTION_PLACEHOLDER,
    Question,
    final_expression_program,
    find_session,
    load_session,
    parse_session,
    solution_blocks,
)

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "session"
SOURCE = FIXTURE / "solutions" / "fixture.ipynb"


def notebook(*cells, course=None):
    """A notebook from (kind, source, grader metadata or None) triples."""
    made = []
    for i, (kind, source, grader) in enumerate(cells):
        meta = {} if grader is None else {"grader": grader}
        maker = v4.new_code_cell if kind == "code" else v4.new_markdown_cell
        made.append(maker(source, id=f"c{i}", metadata=meta))
    course = {"session": "H09", "name": "demo"} if course is None else course
    return v4.new_notebook(cells=made, metadata={"course": course})


def value_q(qid="q1", name="x", **extra):
    return {"id": qid, "kind": "value", "name": name, "points": 1, **extra}


def function_q(qid="q2", name="f", **extra):
    return {"id": qid, "kind": "function", "name": name, "points": 2, **extra}


VALUE_CELL = ("code", "### BEGIN SOLUTION\nx = 1\n### END SOLUTION", value_q())
FUNCTION_CELL = ("code", "def f(a):\n    ### BEGIN SOLUTION\n    return a\n    ### END SOLUTION", function_q())
HIDDEN_CELL = ("code", "[(1,), (2,)]", {"hidden_for": "q2"})


def test_fixture_questions_match_the_raw_notebook_json():
    session = load_session(SOURCE)
    raw = json.loads(SOURCE.read_text(encoding="utf-8"))
    metas = [c["metadata"]["grader"] for c in raw["cells"] if "grader" in c["metadata"]]
    questions = [m for m in metas if "id" in m]
    hidden = {m["hidden_for"]: "".join(c["source"]) for c in raw["cells"]
              for m in [c["metadata"].get("grader", {})] if "hidden_for" in m}
    assert session.session_id == raw["metadata"]["course"]["session"] == "H00"
    assert session.name == "fixture"
    assert session.ids == tuple(m["id"] for m in questions)
    for q, m in zip(session.questions, questions):
        assert (q.kind, q.name, q.points) == (m["kind"], m["name"], m["points"])
        assert q.tolerance == {**DEFAULT_TOLERANCE, **m.get("tolerance", {})}
        assert q.public == m.get("public", {})
        assert q.hidden_calls == hidden.get(q.id)
    assert session.max_points == sum(m["points"] for m in questions)
    assert session.question("q3").kind == "function"
    with pytest.raises(KeyError):
        session.question("q99")


def test_questions_are_frozen():
    q = load_session(SOURCE).questions[0]
    assert isinstance(q, Question)
    with pytest.raises(AttributeError):
        q.points = 100


def test_source_hash_is_canonical_and_tracks_changes():
    first, second = load_session(SOURCE), load_session(SOURCE)
    expected = hashlib.sha256(nbformat.writes(nbformat.read(SOURCE, as_version=4)).encode()).hexdigest()
    assert first.source_hash == second.source_hash == expected
    nb = nbformat.read(SOURCE, as_version=4)
    nb.cells[3].source += "\n# an edit"
    assert parse_session(nb).source_hash != first.source_hash


def test_minimal_session_parses():
    session = parse_session(notebook(VALUE_CELL, FUNCTION_CELL, HIDDEN_CELL))
    assert session.ids == ("q1", "q2")
    assert session.questions[1].hidden_calls == "[(1,), (2,)]"
    assert session.questions[0].hidden_calls is None


BAD = [
    ("duplicate question id", [VALUE_CELL, ("code", "y = 2", value_q(name="y"))]),
    ("unknown kind", [("code", "x = 1", value_q(kind="number"))]),
    ("has no hidden cell", [VALUE_CELL, FUNCTION_CELL]),
    ("missing 'name'", [("code", "x = 1", {"id": "q1", "kind": "value", "points": 1})]),
    ("never closed", [("code", "### BEGIN SOLUTION\nx = 1", value_q())]),
    ("without a BEGIN", [("code", "x = 1\n### END SOLUTION", value_q())]),
    ("inside another", [("code", "### BEGIN SOLUTION\n### BEGIN SOLUTION\nx = 1\n### END SOLUTION\n"
                                 "### END SOLUTION", value_q())]),
    ("malformed marker", [("code", "## BEGIN SOLUTION\nx = 1\n## END SOLUTION", value_q())]),
    ("malformed marker", [("code", "### begin solution\nx = 1\n### END SOLUTION", value_q())]),
    ("only supported in code cells", [VALUE_CELL, ("markdown", "### BEGIN SOLUTION\nyes\n### END SOLUTION", None)]),
    ("hidden cell for unknown question", [VALUE_CELL, ("code", "[(1,)]", {"hidden_for": "q7"})]),
    ("which is a value question", [VALUE_CELL, ("code", "[(1,)]", {"hidden_for": "q1"})]),
    ("a second hidden cell", [FUNCTION_CELL, HIDDEN_CELL, HIDDEN_CELL]),
    ("must end with an expression", [FUNCTION_CELL, ("code", "calls = [(1,)]", {"hidden_for": "q2"})]),
    ("does not parse", [FUNCTION_CELL, ("code", "[(1,)", {"hidden_for": "q2"})]),
    ("'points' must be a positive number", [("code", "x = 1", value_q(points=0))]),
    ("'points' must be a positive number", [("code", "x = 1", value_q(points=True))]),
    ("'points' must be a positive number", [("code", "x = 1", value_q(points="2"))]),
    ("unknown grader metadata keys", [("code", "x = 1", value_q(point=1))]),
    ("unknown 'public' keys", [("code", "x = 1", value_q(public={"typ": "float"}))]),
    ("unknown public type", [("code", "x = 1", value_q(public={"type": "number"}))]),
    ("only make sense for a function", [("code", "x = 1", value_q(public={"cases": "[]"}))]),
    ("'range' must be", [("code", "x = 1", value_q(public={"range": [0]}))]),
    ("'choices' must be a list", [("code", "x = 1", value_q(public={"choices": ["a"]}))]),
    ("'choices' must be a list", [("code", "x = 1", value_q(public={"choices": ["a", "a"]}))]),
    ("'choices' must be a list", [("code", "x = 1", value_q(public={"choices": [0.5, 1.5]}))]),
    ("'choices' must be a list", [("code", "x = 1", value_q(public={"choices": "ab"}))]),
    ("'choices' only make sense for a value", [FUNCTION_CELL, HIDDEN_CELL,
                                               ("code", "y = 1", function_q(qid="q3", name="g",
                                                                            public={"choices": [1, 2]}))]),
    ("'book' must name an item", [("code", "x = 1", value_q(book=""))]),
    ("'book' must name an item", [("code", "x = 1", value_q(book=12))]),
    ("'book' must name an item", [("code", "x = 1", value_q(book="x" * 121))]),
    ("low > high", [("code", "x = 1", value_q(public={"range": [2, 1]}))]),
    ("'shape' must be", [("code", "x = 1", value_q(public={"shape": [-1]}))]),
    ("tolerance rtol must be", [("code", "x = 1", value_q(tolerance={"rtol": -1}))]),
    ("unknown tolerance keys", [("code", "x = 1", value_q(tolerance={"rel": 1e-3}))]),
    ("reserved by the self-check", [("code", "check = 1", value_q(name="check"))]),
    ("is not a Python identifier", [("code", "x = 1", value_q(name="two words"))]),
    ("both grade", [VALUE_CELL, ("code", "x = 2", value_q(qid="q3"))]),
    ("must be a short identifier", [("code", "x = 1", value_q(qid="1st"))]),
    ("no question cells", [("code", "x = 1", None)]),
    ("needs a '# PLACEHOLDER", [("code", "### BEGIN SOLUTION\ndef f(a):\n    return a\n### END SOLUTION",
                                 function_q()), HIDDEN_CELL]),
    ("needs a '# PLACEHOLDER", [("code", "for i in range(2):\n    ### BEGIN SOLUTION\n    x = i\n"
                                         "    ### END SOLUTION", value_q())]),
    ("needs a '# PLACEHOLDER", [VALUE_CELL, ("code", "### BEGIN SOLUTION\ny = 1\n### END SOLUTION", None)]),
    ("student notebook", [VALUE_CELL, ("code", "check = None", {"setup": True})]),
    ("grader metadata on a markdown cell", [VALUE_CELL, ("markdown", "text", value_q(qid="q5", name="z"))]),
]


@pytest.mark.parametrize("needle, cells", BAD, ids=[f"{i}-{b[0]}" for i, b in enumerate(BAD)])
def test_malformed_sources_raise_clear_errors(needle, cells):
    with pytest.raises(ValueError, match=None) as info:
        parse_session(notebook(*cells))
    assert needle in str(info.value)


def test_book_items_and_choices_are_read():
    cells = [("code", "x = 'b'", value_q(book=" Exercise 1.5 ", public={"type": "str",
                                                                         "choices": ["a", "b"]})),
             ("markdown", "the model answer", {"id": "q2", "kind": "manual", "points": 1,
                                                "rubric": "1 point: the reason", "book": "Exercise 1.5"})]
    first, second = parse_session(notebook(*cells)).questions
    assert first.book == "Exercise 1.5" and first.public["choices"] == ["a", "b"]
    assert second.book == "Exercise 1.5"
    assert parse_session(notebook(VALUE_CELL)).questions[0].book == ""


def test_errors_name_the_cell():
    cells = [("markdown", "# title", None), VALUE_CELL, ("code", "y = 2", value_q(name="y"))]
    with pytest.raises(ValueError, match=r"cell 2 \(id 'c2'\): duplicate question id 'q1'"):
        parse_session(notebook(*cells))


@pytest.mark.parametrize("course", [{}, {"session": "H01"}, {"session": "H 01", "name": "x"}])
def test_session_metadata_is_required(course):
    with pytest.raises(ValueError, match="course"):
        parse_session(notebook(VALUE_CELL, course=course))


def test_default_placeholders():
    inside = "def f(a):\n    '''doc'''\n### BEGIN SOLUTION\n    b = a\n### END SOLUTION\n    return b"
    [block] = solution_blocks(inside)
    assert (block.begin, block.end) == (2, 4)
    assert block.placeholder == ("    " + FUNCTION_PLACEHOLDER,)
    [block] = solution_blocks("%matplotlib inline\n### BEGIN SOLUTION\nx = 3\n### END SOLUTION", "x")
    assert block.placeholder == ("x = None  # your answer",)


def test_explicit_placeholders_keep_their_indentation():
    source = ("for i in range(2):\n    ### BEGIN SOLUTION\n    # PLACEHOLDER: total = 0\n"
              "    # PLACEHOLDER: pass\n    total = i\n    ### END SOLUTION")
    [block] = solution_blocks(source)
    assert block.placeholder == ("    total = 0", "    pass")


def test_final_expression_program_stores_the_last_expression():
    program = final_expression_program("a = 2\n# comment\n[(a,), (a + 1,)]", "_calls")
    scope = {}
    exec(program, scope)
    assert scope["_calls"] == [(2,), (3,)]
    with pytest.raises(ValueError, match="must end with an expression"):
        final_expression_program("a = 2", "_calls")


def test_find_session_by_id_name_and_path(tmp_path):
    assert find_session("H00", FIXTURE / "solutions").name == "fixture"
    assert find_session("h00", FIXTURE / "solutions").session_id == "H00"
    assert find_session("fixture", FIXTURE / "solutions").session_id == "H00"
    assert find_session(str(SOURCE), tmp_path).session_id == "H00"
    with pytest.raises(ValueError, match=r"no session 'H42'.*H00 \(fixture\)"):
        find_session("H42", FIXTURE / "solutions")
    with pytest.raises(ValueError, match="does not exist"):
        find_session("H00", tmp_path / "nowhere")


def test_find_session_reports_ambiguity_and_broken_sources(tmp_path):
    shutil.copy(SOURCE, tmp_path / "fixture.ipynb")
    shutil.copy(SOURCE, tmp_path / "copy.ipynb")
    (tmp_path / "broken.ipynb").write_text("{not json")
    with pytest.raises(ValueError, match="ambiguous"):
        find_session("H00", tmp_path)
    with pytest.raises(ValueError, match="unreadable sources: broken.ipynb"):
        find_session("H77", tmp_path)


def test_load_session_rejects_non_notebooks(tmp_path):
    bad = tmp_path / "bad.ipynb"
    bad.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ValueError, match="not UTF-8"):
        load_session(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a readable notebook"):
        load_session(bad)
    with pytest.raises(ValueError, match="cannot read"):
        load_session(tmp_path / "missing.ipynb")
