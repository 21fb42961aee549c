"""Time every slider of every session notebook, driving the widgets' callbacks headlessly.

Run:  python bench/widgets.py [solutions/bakery.ipynb ...]

Each solution notebook's code cells are executed in one namespace (Agg backend, working folder
``notebooks/``); every :class:`course.widgets.Interactive` found in it is then driven: each slider
is moved to a sequence of positions across its range (on the slider's own grid of steps, the
only values a browser slider sends), one at a time, exactly as a user's move would trigger the
callback (compute, update the artists in place, redraw the PNG).  The script prints, for each
figure and slider, the median and the worst update time against its target: 100 ms for a slider
with ``continuous_update=True`` (it redraws while dragged), 300 ms for one with
``continuous_update=False`` (it redraws once, on release); then the worst median over all the
sliders and over the continuous ones.  After the last move of each slider it also checks that
the panel's PNG has exactly the pixels of ``savefig`` (the panel's cached text glyphs and PNG
writer must not change one), and it exits with status 1 if one differs.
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
from PIL import Image  # noqa: E402

from course.widgets import PIXEL_RATIO, Interactive  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET = 0.100            # seconds, median of a slider that redraws while it is dragged
RELEASE_TARGET = 0.300    # seconds, median of a slider that redraws when it is released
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
    """Up to ``moves`` positions spread over the slider's range, on its grid ``min + k step``."""
    lo, hi = widget.min, widget.max
    step = getattr(widget, "step", None) or (hi - lo) / max(moves - 1, 1) or 1
    positions = np.unique(np.round(np.linspace(0, round((hi - lo) / step), moves)).astype(int))
    values = np.minimum(lo + positions * step, hi)
    if isinstance(widget.value, (int, np.integer)) and not isinstance(widget.value, bool):
        values = np.unique(np.round(values).astype(int))
    else:
        values = np.unique(np.round(values, 10))
    return [v.item() for v in values if v != widget.value] or [widget.value]


def decoded(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def same_as_savefig(ui: Interactive) -> bool:
    """Whether the panel's last PNG has the pixels of ``savefig`` at the panel's resolution."""
    buffer = io.BytesIO()
    fig = ui.figure.fig
    fig.savefig(buffer, format="png", dpi=PIXEL_RATIO * fig.dpi)
    return bool(np.array_equal(decoded(ui.png), decoded(buffer.getvalue())))


def time_interactive(ui: Interactive) -> list[tuple[str, float, float, bool, bool]]:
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
        exact = same_as_savefig(ui)
        widget.value = start_value
        if seconds:
            rows.append((name, float(np.median(seconds)), float(np.max(seconds)), bool(widget.continuous_update), exact))
    return rows


def main(paths: list[str]) -> int:
    notebooks = [Path(p) for p in paths] or sorted((ROOT / "solutions").glob("*.ipynb"))
    worst = worst_all = 0.0
    inexact = 0
    for path in notebooks:
        t0 = time.perf_counter()
        namespace = run_notebook(path)
        run_time = time.perf_counter() - t0
        interactives = [(k, v) for k, v in namespace.items() if isinstance(v, Interactive)]
        print(f"{path.name}: executed in {run_time:.1f} s, {len(interactives)} interactive figure(s)")
        for key, ui in interactives:
            for name, median, top, continuous, exact in time_interactive(ui):
                target = TARGET if continuous else RELEASE_TARGET
                status = ("ok" if median <= target else "SLOW") + ("" if continuous else ", on release")
                status += "" if exact else ", PIXELS DIFFER FROM SAVEFIG"
                inexact += not exact
                if continuous:
                    worst = max(worst, median)
                worst_all = max(worst_all, median)
                print(f"  {key:>18s}.{name:<12s} median {median * 1e3:6.1f} ms  max {top * 1e3:6.1f} ms"
                      f"  ratio to target {median / target:4.2f}  [{status}]")
    print(f"worst median over continuous sliders: {worst * 1e3:.1f} ms (target {TARGET * 1e3:.0f} ms)")
    print(f"worst median over all sliders: {worst_all * 1e3:.1f} ms (target {RELEASE_TARGET * 1e3:.0f} ms)")
    print(f"sliders whose last PNG differs from savefig: {inexact}")
    return 1 if inexact else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
