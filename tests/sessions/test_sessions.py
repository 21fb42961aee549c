"""Every session notebook: runs headless, is in sync with its source, grades as it should.

For each ``solutions/<name>.ipynb``:
- the solution and the generated student notebook execute top to bottom with no error
  (nbclient, a timeout per cell, well under a minute);
- ``python -m grader assign --check`` finds the committed student notebook up to date;
- grading the solution gives full marks, grading the untouched student notebook gives 0;
- the interactive figures' callbacks, driven headlessly, change the figures' data.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

from grader.authoring import load_session

ROOT = Path(__file__).resolve().parents[2]
SOURCES = sorted((ROOT / "solutions").glob("*.ipynb"))
IDS = [p.stem for p in SOURCES]
CELL_TIMEOUT = 120
NOTEBOOK_BUDGET = 60.0

pytestmark = pytest.mark.skipif(not SOURCES, reason="no session notebook in solutions/ yet")


def execute(path: Path) -> float:
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                            resources={"metadata": {"path": str(ROOT / "notebooks")}})
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first error
    return time.perf_counter() - start


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_solution_runs_headless(source):
    assert execute(source) < NOTEBOOK_BUDGET


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_student_version_runs_headless(source):
    assert execute(ROOT / "notebooks" / source.name) < NOTEBOOK_BUDGET


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_student_notebook_is_up_to_date(source):
    done = subprocess.run([sys.executable, "-m", "grader", "assign", str(source), "--check"],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_solution_full_marks_student_zero(source, tmp_path):
    session = nbformat.read(source, as_version=4).metadata["course"]["session"]
    submissions = tmp_path / "submissions"
    submissions.mkdir()
    shutil.copy(source, submissions / "solution.ipynb")
    shutil.copy(ROOT / "notebooks" / source.name, submissions / "untouched.ipynb")
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "grader", "grade", session, str(submissions),
                           "--out", str(out), "--jobs", "2"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    rows = {row["student"]: row for row in csv.DictReader(open(out / "grades.csv", encoding="utf-8"))}
    # questions graded by hand stay at 0 until the instructor's review: the rest is full marks
    by_hand = sum(q.points for q in load_session(source).manual_questions)
    assert float(rows["solution"]["max"]) > by_hand, rows["solution"]
    assert float(rows["solution"]["total"]) == float(rows["solution"]["max"]) - by_hand, rows["solution"]
    assert float(rows["untouched"]["total"]) == 0.0, rows["untouched"]


def _namespace_of(source: Path) -> dict:
    matplotlib.use("Agg")
    nb = nbformat.read(source, as_version=4)
    namespace: dict = {"__name__": "__main__"}
    cwd = os.getcwd()
    os.chdir(ROOT / "notebooks")
    try:
        for cell in nb.cells:
            if cell.cell_type == "code":
                exec(compile(cell.source, source.name, "exec"), namespace)
    finally:
        os.chdir(cwd)
    return namespace


def _artist_data(figure) -> list:
    """Every array-like datum of a figure's artists, to see whether an update changed any."""
    data = []
    for artist in figure.fig.findobj():
        for getter in ("get_paths", "get_offsets", "get_xydata", "get_array", "get_text", "get_height"):
            fn = getattr(artist, getter, None)
            if fn is None:
                continue
            try:
                value = fn()
            except Exception:
                continue
            if getter == "get_paths":
                value = [p.vertices.copy() for p in value]
            data.append(repr(np.asarray(value, dtype=object) if not isinstance(value, str) else value))
    return data


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_widget_callbacks_change_the_figure(source):
    from course.widgets import Interactive

    namespace = _namespace_of(source)
    interactives = [v for v in namespace.values() if isinstance(v, Interactive)]
    assert interactives, f"{source.name} has no interactive figure"
    for ui in interactives:
        for name, widget in ui.sliders.items():
            before = _artist_data(ui.figure)
            image_before = getattr(ui.view, "value", None)
            start = widget.value
            widget.value = widget.max if widget.value != widget.max else widget.min
            assert _artist_data(ui.figure) != before or getattr(ui.view, "value", None) != image_before, \
                f"moving slider {name!r} changed nothing in the figure"
            widget.value = start
    plt.close("all")


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_student_notebook_holds_no_solution_nor_hidden_input(source):
    """Neither the hidden calls nor a line of any solution block reaches the student's notebook."""
    from grader.authoring import grader_metadata, load_session, solution_blocks

    session = load_session(source)
    student_text = (ROOT / "notebooks" / source.name).read_text(encoding="utf-8")
    student = nbformat.reads(student_text, as_version=4)
    student_sources = "\n".join(cell.source for cell in student.cells)
    for question in session.questions:
        if question.hidden_calls:
            for line in question.hidden_calls.splitlines():
                if len(line.strip()) > 12:
                    assert line.strip() not in student_sources, (question.id, line)
    # a solution line that the source also has outside its solution blocks is public anyway
    solution_lines, public_lines = set(), set()
    for cell in session.notebook.cells:
        if cell.cell_type != "code" or (grader_metadata(cell) or {}).get("hidden_for"):
            continue
        lines = [line.strip() for line in cell.source.splitlines()]
        meta = grader_metadata(cell) or {}
        value_name = meta.get("name") if meta.get("kind") == "value" else None
        inside = set()
        for block in solution_blocks(cell.source, value_name=value_name):
            inside.update(range(block.begin, block.end + 1))
        for i, line in enumerate(lines):
            (solution_lines if i in inside else public_lines).add(line)
    secret = {line for line in solution_lines - public_lines if len(line) > 20 and not line.startswith("#")}
    assert secret, f"{source.name}: no solution line to look for"
    leaked = sorted(line for line in secret if line in student_sources)
    assert not leaked, (source.name, leaked)


@pytest.mark.parametrize("source", SOURCES, ids=IDS)
def test_setup_cell_is_short_and_holds_only_the_public_specs(source, capsys):
    """The self-check set-up is a few readable lines; its encoded specs are exactly the public ones."""
    from grader.assign import public_specs
    from grader.authoring import load_session
    from grader.selfcheck import decode_specs

    session = load_session(source)
    student = nbformat.read(ROOT / "notebooks" / source.name, as_version=4)
    (setup,) = [cell for cell in student.cells if cell.get("metadata", {}).get("grader", {}).get("setup")]
    lines = setup.source.splitlines()
    assert len(lines) <= 10, setup.source
    assert all(len(line) <= 100 for line in lines[:-1]), setup.source   # only the specs' line is long
    encoded = lines[-1].split('"')[1]
    specs = decode_specs(encoded)
    assert specs == [dict(spec, tolerance=dict(spec["tolerance"]), public=dict(spec["public"]))
                     for spec in public_specs(session)]
    text = repr(specs)
    for question in session.questions:
        for line in (question.hidden_calls or "").splitlines():
            if len(line.strip()) > 12:
                assert line.strip() not in text, (question.id, line)
    namespace: dict = {}
    exec(setup.source, namespace)                     # offline: nothing but the kit is needed
    first = session.questions[0]
    assert namespace["check"](first.id) is False
    assert f"`{first.name}` is not defined yet" in capsys.readouterr().out
