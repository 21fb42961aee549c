"""The question table: which solutions only call the kit, the 10% rule, the book items.

The classifier is checked on solutions written both ways (reading the kit's result, doing the
mathematics), on the ways a kit answer can be dressed up (a model built in the arguments, an
input prepared on the line before, a sign), and on the real sessions: every session obeys the
rule, names a book item for every question, Exercises 1.1-1.7 and Remark 1.11(iii) are graded
somewhere, and docs/questions.md is the table the command writes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from grader.authoring import load_session
from grader.question_table import (MAX_KIT_SHARE, REQUIRED_ITEMS, QuestionRow, answered_by_kit,
                                   book_items, called_kit_functions, markdown, problems,
                                   session_rows, solution_code)

ROOT = Path(__file__).resolve().parents[2]
SOURCES = sorted((ROOT / "solutions").glob("*.ipynb"))
KIT = {"backward_induction", "return_distribution", "photo_booth", "mc", "machine", "evaluate"}

BY_KIT = [
    "optimal_value = float(backward_induction(mdp).V[0, 0])",
    "week1_policy = np.array(sol.policy[0])",                       # reading an earlier kit result
    "law = return_distribution(photo_booth(np.arange(1.0, 7.0), np.full(6, 1 / 6), 4),\n"
    "                          backward_induction(m).policy)",       # the model built in the arguments
    "values = np.arange(1.0, 7.0) / 6\nmdp = photo_booth(values, 4)\nx = float(evaluate(mdp, p)[0, 0])",
    "cost = -backward_induction(machine(C=3.0)).value",             # a sign is no computation
    "x = mc.mean_estimate(walks.returns)\nprint(x)",
    "x = return_distribution(mdp, policy).cvar(0.1)",               # a method of the kit's law
]
OWN_WORK = [
    "next_recovery = (recoveries + 1) / (recoveries + failures + 2)",
    "x = np.sort(samples)[int(np.ceil(n * tau)) - 1]",
    "best = max(range(10), key=lambda r: success(r, 30))",
    "laws = [return_distribution(mdp, p).cvar(0.1) for p in policies]\nbest = max(laws)",
    "V = backward_induction(mdp).V\ngap = V[0, 0] - V[0, 1]",          # the kit's result worked on
    "Q = r + P @ V\nvalue = Q.max(axis=1)",
    "h = v_next[1] / (t + 2)",
    "def f(x):\n    return x",
    "if t < H:\n    x = backward_induction(mdp)",
    "prep = np.full(3, 0.5)\nanswer = prep",                         # computed, then the answer itself
    "x = not backward_induction(mdp).done",
    "x = np.searchsorted(cdf, tau)",                                 # numpy computing, no kit
]


@pytest.mark.parametrize("code", BY_KIT)
def test_kit_answers_are_recognized(code):
    assert answered_by_kit(code, KIT)


@pytest.mark.parametrize("code", OWN_WORK)
def test_own_work_is_recognized(code):
    assert not answered_by_kit(code, KIT)


def test_an_empty_or_print_only_solution_is_not_a_kit_answer():
    assert not answered_by_kit("", KIT)
    assert not answered_by_kit('pick = "b"  # the letter of a choice', KIT)
    assert not answered_by_kit("pick = float(2)", KIT)
    assert not answered_by_kit("print(backward_induction(mdp))", KIT)


def test_the_kit_matters_not_only_the_syntax():
    # the same call, once to the kit, once to a function the student wrote
    assert answered_by_kit("x = backward_induction(mdp)", KIT)
    assert not answered_by_kit("x = my_backward_induction(mdp)", KIT)


def test_not_python_is_a_clear_error():
    with pytest.raises(ValueError, match="not Python"):
        answered_by_kit("x = (", KIT)


def test_solution_code_joins_the_blocks_dedented():
    source = ("def f(x):\n    ### BEGIN SOLUTION\n    y = x + 1\n    return y\n    ### END SOLUTION\n"
              "z = 1\n### BEGIN SOLUTION\nw = 2\n### END SOLUTION\n")
    assert solution_code(source) == "y = x + 1\nreturn y\nw = 2"
    assert called_kit_functions("a = mc.mean_estimate(evaluate(m))\nb = evaluate(m)", KIT) == \
        ("mc.mean_estimate", "evaluate")


def _row(session, question, points, by_kit, book="Chapter 3"):
    return QuestionRow(session, question, "value", points, book, (), by_kit)


def test_the_share_rule_and_the_coverage():
    covered = [_row("H00", f"q{k}", 1, False, item) for k, item in enumerate(REQUIRED_ITEMS)]
    assert problems(covered) == []
    assert len(covered) == 8
    at_limit = covered + [_row("H00", "qk", 8 / 9, True)]          # 8/9 of 8 + 8/9 points: 10%
    assert problems(at_limit) == []
    over = covered + [_row("H00", "qk", 1, True)]                  # 1 point of 9
    assert any("answered by the kit (qk)" in p for p in problems(over))
    missing = [r for r in covered if r.book != "Exercise 1.3"]
    assert problems(missing) == ["Exercise 1.3 is graded in no session"]
    unnamed = covered + [_row("H00", "qx", 1, False, "")]
    assert problems(unnamed) == ["H00 qx: no book item (metadata 'book')"]


def test_book_items_are_read_exactly():
    assert book_items("Exercise 1.4; Proposition 1.15") == {"Exercise 1.4", "Proposition 1.15"}
    assert book_items("Remark 1.11(iii), Chapter 3") == {"Remark 1.11(iii)", "Chapter 3"}
    assert "Remark 1.11(iii)" not in book_items("Remark 1.11(ii)")
    assert "Exercise 1.1" not in book_items("Exercise 1.12")
    assert book_items("the bakery") == set()


@pytest.fixture(scope="module")
def course_rows():
    return [row for source in SOURCES for row in session_rows(load_session(source))]


@pytest.mark.skipif(not SOURCES, reason="no session notebook")
def test_every_session_obeys_the_rules(course_rows):
    assert problems(course_rows) == []
    for session in {r.session for r in course_rows}:
        assert 4 <= sum(r.session == session for r in course_rows) <= 8, session


@pytest.mark.skipif(not SOURCES, reason="no session notebook")
def test_the_questions_page_is_up_to_date(course_rows):
    page = ROOT / "docs" / "questions.md"
    assert page.read_text(encoding="utf-8") == markdown(course_rows), (
        "docs/questions.md is out of date: python -m grader questions solutions/*.ipynb "
        "--markdown docs/questions.md")


def test_the_command_checks_and_writes(tmp_path):
    nb = nbformat.v4.new_notebook(metadata={"course": {"session": "H00", "name": "tiny"}})
    nb.cells = [
        nbformat.v4.new_code_cell("from course.dp import backward_induction"),
        nbformat.v4.new_code_cell("### BEGIN SOLUTION\nx = float(backward_induction(m).value)\n"
                                  "### END SOLUTION",
                                  metadata={"grader": {"id": "q1", "kind": "value", "name": "x",
                                                       "points": 1, "book": "Exercise 1.1"}}),
        nbformat.v4.new_code_cell("### BEGIN SOLUTION\ny = 2 * 3\n### END SOLUTION",
                                  metadata={"grader": {"id": "q2", "kind": "value", "name": "y",
                                                       "points": 1}}),
    ]
    source = tmp_path / "tiny.ipynb"
    nbformat.write(nb, source)
    run = [sys.executable, "-m", "grader", "questions", str(source)]
    done = subprocess.run(run + ["--check"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 1
    assert "H00: 1 of 2 points (50%) are answered by the kit (q1)" in done.stderr
    assert "H00 q2: no book item" in done.stderr
    assert "BY THE KIT" in done.stdout and "backward_induction" in done.stdout
    page = tmp_path / "table.md"
    done = subprocess.run(run + ["--markdown", str(page)], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "| q1 | value | 1 | Exercise 1.1 | `backward_induction` | yes |" in page.read_text()
    broken = subprocess.run(run[:-1] + [str(tmp_path / "missing.ipynb")], cwd=ROOT,
                            capture_output=True, text=True)
    assert broken.returncode == 2 and "cannot read" in broken.stderr
