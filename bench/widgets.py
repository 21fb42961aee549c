"""Time every slider of every session notebook, driving the widgets' callbacks headlessly.

Run:  python bench/widgets.py [solutions/bakery.ipynb ...]

Each solution notebook's code cells are executed in one namespace (Agg backend, working folder
``notebooks/``); every :class:`course.widgets.Interactive` found in it is then driven: each slider
is moved to a sequence of values across its range, one at a time, exactly as a user's move would
trigger the callback (compute, update the artists in place, redraw).  The script prints, for each
figure and slider, the median and the worst update time, against the 100 ms target for sliders
with ``continuous_update=True`` (a slider with ``continuous_update=False`` recomputes only on
release and is reported, not held to the target).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import nbformat  # noqa: E402
import numpy as np  # noqa: E402

from course.widgets import Interactive  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.100
MOVES = 12


def run_notebook(path: Path) -> dict:
    """Execute the code cells of a notebook in a fresh namespace and return it."""
    nb = nbformat.read(path, as_version=4)
    namespace: dict = {"__name__": "__main__"}
    cwd = os.getcwd()
    os.chdir(ROOT / "notebooks")
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the notebook's own prints are not the bench's
            for cell in nb.cells:
                if cell.cell_type == "code" and not cell.source.lstrip().startswith(("%", "!")):
                    exec(compile(cell.source, f"{path.name}", "exec"), namespace)
    finally:
        os.chdir(cwd)
    return namespace


def slider_values(widget, moves: int = MOVES) -> list:
    lo, hi = widget.min, widget.max
    values = np.linspace(lo, hi, moves)
    if isinstance(widget.value, (int, np.integer)) and not isinstance(widget.value, bool):
        values = np.unique(np.round(values).astype(int))
    return [v.item() for v in values if v != widget.value] or [widget.value]


def time_interactive(ui: Interactive) -> list[tuple[str, float, float, bool]]:
    rows = []
    for name, widget in ui.sliders.items():
        start_value = widget.value
        seconds = []
        for value in slider_values(widget):
            before = len(ui.timings)
            t0 = time.perf_counter()
            widget.value = value  # fires the observer, as a slider move does
            elapsed = time.perf_counter() - t0
            if len(ui.timings) > before:
                seconds.append(elapsed)
        widget.value = start_value
        if seconds:
            rows.append((name, float(np.median(seconds)), float(np.max(seconds)), bool(widget.continuous_update)))
    return rows


def main(paths: list[str]) -> int:
    notebooks = [Path(p) for p in paths] or sorted((ROOT / "solutions").glob("*.ipynb"))
    worst = 0.0
    for path in notebooks:
        t0 = time.perf_counter()
        namespace = run_notebook(path)
        run_time = time.perf_counter() - t0
        interactives = [(k, v) for k, v in namespace.items() if isinstance(v, Interactive)]
        print(f"{path.name}: executed in {run_time:.1f} s, {len(interactives)} interactive figure(s)")
        for key, ui in interactives:
            for name, median, top, continuous in time_interactive(ui):
                held = continuous
                status = ("ok" if median <= TARGET else "SLOW") if held else "on release"
                if held:
                    worst = max(worst, median)
                print(f"  {key:>18s}.{name:<12s} median {median * 1e3:6.1f} ms  max {top * 1e3:6.1f} ms"
                      f"  ratio to target {median / TARGET:4.2f}  [{status}]")
    print(f"worst median over continuous sliders: {worst * 1e3:.1f} ms (target {TARGET * 1e3:.0f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
