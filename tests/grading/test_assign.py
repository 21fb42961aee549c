"""The student notebook: generated deterministically, leak-free, runnable, checked for staleness."""

import json
import math
import re
import shutil
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from grader.assign import SETUP_CELL_ID, assign, check, default_out_path, main_assign, render
from grader.authoring import (
    BEGIN_MARKER,
    END_MARKER,
    PLACEHOLDER_PREFIX,
    final_expression_program,
    grader_metadata,
    load_session,
)

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "session"
SOURCE = FIXTURE / "solutions" / "fixture.ipynb"
STUDENT = FIXTURE / "notebooks" / "fixture.ipynb"


@pytest.fixture
def copied(tmp_path):
    """A private copy of the fixture source in tmp/solutions/."""
    (tmp_path / "solutions").mkdir()
    path = tmp_path / "solutions" / "fixture.ipynb"
    shutil.copy(SOURCE, path)
    return path


def solution_namespace():
    """Run the source's code cells (hidden cells excepted) in this process."""
    session = load_session(SOURCE)
    scope = {}
    for cell in session.notebook.cells:
        if cell.cell_type == "code" and "hidden_for" not in grader_metadata(cell):
            exec(cell.source, scope)
    return session, scope


def numbers_in(x):
    """Every float in a (nested) result, flattened."""
    if isinstance(x, dict):
        return [v for item in x.values() for v in numbers_in(item)]
    if isinstance(x, (list, tuple)):
        return [v for item in x for v in numbers_in(item)]
    return [float(v) for v in np.ravel(np.asarray(x, dtype=float))]


def distinctive(values):
    """Text forms of numbers long enough that finding one would not be a coincidence."""
    found = set()
    for v in values:
        if math.isfinite(v) and v not in (0.0, 1.0, -1.0):
            text = repr(v)
            if len(text.lstrip("-")) >= 5:
                found.add(text)
            if v == int(v) and abs(v) >= 100:
                found.add(str(int(v)))
    return found


def test_committed_student_notebook_is_up_to_date():
    assert check(SOURCE, STUDENT), "run python tests/fixtures/session/make_fixture.py"


def test_assign_is_idempotent_and_deterministic(copied, tmp_path):
    out = tmp_path / "a" / "fixture.ipynb"
    assign(copied, out)
    first = out.read_bytes()
    assign(copied, out)
    assert out.read_bytes() == first == render(load_session(copied)).encode("utf-8")
    assert first.endswith(b"}\n")
    again = nbformat.writes(nbformat.reads(first.decode(), as_version=4)) + "\n"
    assert again.encode() == first
    assert check(copied, out)


def test_check_detects_staleness(copied, tmp_path):
    out = tmp_path / "notebooks" / "fixture.ipynb"
    assert not check(copied, out)  # missing
    assign(copied, out)
    assert check(copied, out)
    nb = nbformat.read(copied, as_version=4)
    nb.cells[0].source += " (edited)"
    nbformat.write(nb, copied)
    assert not check(copied, out)
    assign(copied, out)
    out.write_bytes(out.read_bytes().replace(b"Question 1", b"Question one"))
    assert not check(copied, out)


def test_main_assign_default_out_and_check(copied, tmp_path, capsys):
    out = default_out_path(copied)
    assert out == tmp_path / "notebooks" / "fixture.ipynb"
    assert main_assign([str(copied), "--check"]) == 1
    assert "is missing for" in capsys.readouterr().err
    assert main_assign([str(copied)]) == 0
    assert out.exists() and "wrote" in capsys.readouterr().out
    assert main_assign([str(copied), "--check"]) == 0
    out.write_text("{}")
    assert main_assign([str(copied), "--check"]) == 1
    err = capsys.readouterr().err
    assert "out of date" in err and "python -m grader assign" in err
    custom = tmp_path / "elsewhere.ipynb"
    assert main_assign([str(copied), "--out", str(custom)]) == 0 and custom.exists()
    assert main_assign([str(tmp_path / "absent.ipynb")]) == 2
    assert main_assign(["--bogus"]) == 2
    with pytest.raises(ValueError, match="refusing to overwrite"):
        assign(copied, copied)


def test_student_notebook_layout():
    session = load_session(SOURCE)
    nb = nbformat.read(STUDENT, as_version=4)
    ids = [c.id for c in nb.cells]
    assert len(ids) == len(set(ids))
    assert nb.metadata == {
        "course": {"session": "H00", "name": "fixture"},
        "kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"},
        "language_info": {"name": "python"},
    }
    assert nb.cells[0].cell_type == "markdown" and "H00" in nb.cells[0].source
    assert nb.cells[1].id == SETUP_CELL_ID and nb.cells[1].metadata["grader"] == {"setup": True}
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None
        assert "hidden_for" not in grader_metadata(cell)
    for q in session.questions:
        at = ids.index(q.id)
        assert nb.cells[at].metadata["grader"] == {"id": q.id, "kind": q.kind, "name": q.name, "points": q.points}
        follow = nb.cells[at + 1]
        assert (follow.id, follow.source, follow.metadata["grader"]) == (f"{q.id}-check", f'check("{q.id}")',
                                                                         {"check": q.id})
    sources = {c.id: c.source for c in nb.cells}
    assert sources["q1"].startswith("expected_square = None  # your answer")
    assert "primes = None  # replace None by an integer array" in sources["q2"]
    assert '    raise NotImplementedError("replace this line with your code")' in sources["q3"]
    assert sources["q4"].count("raise NotImplementedError") == 1
    for source in sources.values():
        assert BEGIN_MARKER not in source and END_MARKER not in source and PLACEHOLDER_PREFIX not in source


def test_student_notebook_leaks_no_solution_hidden_input_or_reference_value():
    session, scope = solution_namespace()
    text = STUDENT.read_text(encoding="utf-8")
    student_code = "\n".join(c.source for c in nbformat.reads(text, as_version=4).cells)
    # 1. no solution line
    solution_lines = []
    for cell in session.notebook.cells:
        inside = False
        for line in cell.source.split("\n"):
            if line.strip() in (BEGIN_MARKER, END_MARKER):
                inside = line.strip() == BEGIN_MARKER
            elif inside and line.strip() and PLACEHOLDER_PREFIX not in line:
                solution_lines.append(line.strip())
    assert len(solution_lines) >= 6
    for line in solution_lines:
        assert line not in student_code
    # 2. no hidden source, no hidden input
    needles = set()
    for q in session.questions:
        if q.kind != "function":
            needles |= distinctive(numbers_in(scope[q.name]))
            continue
        for line in q.hidden_calls.split("\n"):
            if len(line.strip()) > 3:
                assert line.strip() not in student_code
        calls_scope = {"np": np, "math": math}
        exec(final_expression_program(q.hidden_calls, "_calls"), calls_scope)
        for call in calls_scope["_calls"]:
            args, kwargs = (call["args"], call["kwargs"]) if isinstance(call, dict) else (call, {})
            needles |= distinctive(numbers_in(list(args) + list(kwargs.values())))
            # 3. no reference value: the solution's results on the hidden calls
            needles |= distinctive(numbers_in(scope[q.name](*args, **kwargs)))
    assert len(needles) >= 15
    leaked = sorted(n for n in needles if re.search(r"(?<![\d.])" + re.escape(n) + r"(?![\d])", text))
    assert leaked == []


def test_untouched_student_notebook_runs_without_error(tmp_path):
    nb = nbformat.read(STUDENT, as_version=4)
    NotebookClient(nb, timeout=60, kernel_name="python3", allow_errors=False,
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = {c.id: "".join(o.get("text", "") for o in c.outputs) for c in nb.cells if c.cell_type == "code"}
    results = {c.id: [o["data"]["text/plain"] for o in c.outputs if o.output_type == "execute_result"]
               for c in nb.cells if c.cell_type == "code"}
    for qid in ("q1", "q2", "q3", "q4"):
        assert results[f"{qid}-check"] == ["False"]
    assert "still None" in outputs["q1-check"]
    assert "still None" in outputs["q2-check"]
    assert "NotImplementedError" in outputs["q3-check"]
    assert "NotImplementedError" in outputs["q4-check"]
    assert json.dumps(outputs).count("Traceback") == 0


def test_cell_ids_stay_unique_when_the_source_ids_clash(tmp_path):
    nb = nbformat.read(SOURCE, as_version=4)
    nb.cells[0]["id"] = "q1"          # taken by question q1's cell in the student version
    nb.cells[1]["id"] = "cell-2"      # the fallback id of cell 2
    nb.cells[2]["id"] = "imports"     # the id of cell 1 in the fixture
    nb.cells[3]["id"] = "cell-1"
    path = tmp_path / "solutions" / "clash.ipynb"
    path.parent.mkdir()
    nbformat.write(nb, path)
    student = nbformat.reads(render(load_session(path)), as_version=4)
    ids = [c.id for c in student.cells]
    assert len(ids) == len(set(ids)) and "q1" in ids and "q1-check" in ids
