"""The student's self-check: public checks only, plain words, never raising."""

from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from grader.assign import public_specs
from grader.authoring import grader_metadata, load_session
from grader.selfcheck import make_checker

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "session"
SOURCE = FIXTURE / "solutions" / "fixture.ipynb"
STUDENT = FIXTURE / "notebooks" / "fixture.ipynb"
SPECS = public_specs(load_session(SOURCE))


def run(namespace, qid, capsys):
    result = make_checker(SPECS, namespace)(qid)
    return result, capsys.readouterr().out


def test_specs_hold_only_public_fields():
    for spec in SPECS:
        assert set(spec) == {"id", "kind", "name", "points", "tolerance", "public"}
        assert set(spec["public"]) <= {"type", "shape", "range", "cases"}


@pytest.mark.parametrize("value, ok, words", [
    (None, False, "still None"),
    ([15.0], False, "should be a number"),
    ("15", False, "should be a number"),
    (True, False, "should be a number"),
    (float("nan"), False, "is NaN"),
    (40.0, False, "should lie in [1, 36]"),
    (15.5, True, "passes the public checks"),
    (np.float64(2.0), True, "passes the public checks"),
    (7, True, "passes the public checks"),
])
def test_value_question_checks(value, ok, words, capsys):
    result, out = run({"expected_square": value}, "q1", capsys)
    assert result is ok and words in out and out.startswith("q1: ")


def test_a_wrong_value_can_pass_the_public_checks(capsys):
    # 20.0 is not the answer (91/6), yet it is a number within the public range: the check says so honestly
    result, out = run({"expected_square": 20.0}, "q1", capsys)
    assert result is True and "hidden checks" in out


@pytest.mark.parametrize("value, ok, words", [
    (np.array([101, 103]), True, "passes"),
    (np.array([[101, 103]]), False, "has shape (1, 2), but the expected shape is (any)"),
    (np.array([99, 101]), False, "should lie in [100, 140]"),
    ([101, 103], False, "should be a numpy array"),
    (np.array([101.0, np.nan]), False, "contains NaN"),
])
def test_array_question_checks(value, ok, words, capsys):
    result, out = run({"primes": value}, "q2", capsys)
    assert result is ok and words in out, out


STUDENT_CODE = {
    "undefined": ("", False, "is not defined yet"),
    "not callable": ("softplus = 3.0", False, "should be a function"),
    "placeholder": ("def softplus(x):\n    raise NotImplementedError('replace this line with your code')",
                    False, "still raises NotImplementedError"),
    "wrong": ("def softplus(x):\n    return np.exp(x)", False, "returned 1.0, but 0.6931471805599453 was expected"),
    "raises": ("def softplus(x):\n    return 1 / 0", False, "raised ZeroDivisionError: division by zero"),
    "exits": ("def softplus(x):\n    raise SystemExit(1)", False, "the check could not finish: SystemExit"),
    "interrupted": ("def softplus(x):\n    raise KeyboardInterrupt", False, "interrupted"),
    "naive but right on the public cases": ("def softplus(x):\n    return np.log(1 + np.exp(x))", True,
                                            "passes the 2 public cases"),
}


@pytest.mark.parametrize("case", list(STUDENT_CODE))
def test_function_question_checks_never_raise(case, capsys):
    code, ok, words = STUDENT_CODE[case]
    namespace = {"np": np}
    exec(code, namespace)
    result, out = run(namespace, "q3", capsys)
    assert result is ok and words in out, out


def test_function_results_are_checked_against_the_public_type(capsys):
    namespace = {}
    exec("def discounted_return(r, gamma=1.0):\n    return [sum(r)]", namespace)
    result, out = run(namespace, "q4", capsys)
    assert result is False and "should be a number" in out


def test_unknown_question_and_all_questions(capsys):
    checker = make_checker(SPECS, {})
    assert checker("q9") is False
    assert "no question 'q9'" in capsys.readouterr().out
    assert checker() is False
    assert capsys.readouterr().out.count("\n") == len(SPECS)
    assert "q1, q2, q3, q4" in repr(checker)


def solved_student_notebook():
    """The student notebook with every question cell holding the source's solution cell."""
    source = nbformat.read(SOURCE, as_version=4)
    solutions = {grader_metadata(c)["id"]: c.source for c in source.cells if "id" in grader_metadata(c)}
    nb = nbformat.read(STUDENT, as_version=4)
    for cell in nb.cells:
        if cell.id in solutions:
            cell.source = solutions[cell.id]
    return nb


def test_self_check_in_a_real_kernel_passes_on_the_solution(tmp_path):
    nb = solved_student_notebook()
    NotebookClient(nb, timeout=60, kernel_name="python3", allow_errors=False,
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    for cell in nb.cells:
        if "check" in grader_metadata(cell):
            text = "".join(o.get("text", "") for o in cell.outputs)
            result = [o["data"]["text/plain"] for o in cell.outputs if o.output_type == "execute_result"]
            assert result == ["True"] and "passes" in text, text


@pytest.mark.parametrize("value, ok, words", [
    ("b", True, "passes the public checks"),
    (np.str_("c"), True, "passes the public checks"),
    ("e", False, "should be one of 'a', 'b', 'c'"),
    ("B", False, "should be one of"),
    (None, False, "still None"),
    (2, False, "should be a string"),
])
def test_choice_question_checks(value, ok, words, capsys):
    specs = [{"id": "q9", "kind": "value", "name": "pick", "points": 1,
              "tolerance": {"rtol": 0.0, "atol": 0.0},
              "public": {"type": "str", "choices": ["a", "b", "c"]}}]
    result = make_checker(specs, {"pick": value})("q9")
    out = capsys.readouterr().out
    assert result is ok and words in out


@pytest.mark.parametrize("value, ok", [(2, True), (np.int64(3), True), (2.0, True), (4, False),
                                       (True, False), ("2", False)])
def test_integer_choices_accept_any_integer_type(value, ok, capsys):
    specs = [{"id": "q9", "kind": "value", "name": "pick", "points": 1,
              "tolerance": {"rtol": 0.0, "atol": 0.0}, "public": {"choices": [1, 2, 3]}}]
    assert make_checker(specs, {"pick": value})("q9") is ok
