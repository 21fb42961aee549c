"""Sliders wired to an updatable figure of :mod:`course.plots`.

A notebook cell builds a figure once, a ``compute`` function that turns slider
values into new data for that figure, and the sliders; :func:`interactive_figure`
connects them::

    fig = plots.return_law(law_of(p=0.1), alpha=0.1)
    ui = interactive_figure(
        fig,
        lambda p, alpha: {"law": law_of(p), "alpha": alpha, "_text": f"p = {p}"},
        {"p": slider("p", 0.1, 0.0, 0.5, 0.01), "alpha": slider("alpha", 0.1, 0.01, 1.0, 0.01)},
    )
    ui  # or display(ui.widget)

Each slider move calls ``compute(**values)``, passes the returned keyword
arguments to ``figure.update`` (which changes the artists in place) and redraws.

How the figure is shown depends on the matplotlib backend:

- with ``%matplotlib widget`` (ipympl) the figure canvas is itself a widget; it
  is placed in the box and redrawn with ``canvas.draw_idle()``;
- with any other backend (the default inline backend, or Agg without a notebook)
  the figure is rendered to PNG in an ``ipywidgets.Image`` after each change,
  which costs a single draw and works headless (the pixels of ``savefig``, drawn by
  a :class:`course.render.PanelCanvas` that the panel keeps, which reuses the glyph
  images of unchanged texts, and written by :func:`png_from_rgba`: about twice as
  fast as ``savefig``).  The figure is then closed in pyplot so that the
  inline backend does not show a second, static copy at the end of the cell; the
  figure object itself stays usable.  Build the figure and the interactive object in
  the same cell, or the inline backend will already have shown the figure once at the
  end of the first cell.

The PNG is drawn at :data:`PIXEL_RATIO` times the figure's dpi and shown at the
figure's own size in CSS pixels (``figsize * dpi``), never wider: sharp on
high-density screens, and not stretched to the width of the output area (it
shrinks, keeping its aspect ratio, when the area is narrower).  The status text
wraps instead of being cut.  Displayed, the panel's output also carries a plain
PNG of its figure (``image/png``, at the figure's size), which viewers without
the widget state (GitHub, nbviewer, a notebook reopened before running it)
can show instead of the widget.
"""

from __future__ import annotations

import base64
import html
import inspect
import io
import time
from collections import deque
from collections.abc import Callable, Mapping

import ipywidgets
import numpy as np
from IPython import get_ipython
from matplotlib.figure import Figure

from .render import PanelCanvas, png_from_rgba

__all__ = ["slider", "interactive_figure", "Interactive", "Panel", "png_from_rgba", "PIXEL_RATIO", "DESCRIPTION_WIDTH"]

#: The figure's PNG has this many device pixels per CSS pixel (2: sharp on high-density screens).
PIXEL_RATIO = 2
#: Width of every slider's description, so that the tracks of a panel start at one x position
#: (wide enough for the longest description of the sessions, "trajectories per step n").
DESCRIPTION_WIDTH = "170px"
#: Width of a whole slider, in CSS pixels: its description, its track and its readout.
_SLIDER_PIXELS = 500
SLIDER_WIDTH = f"{_SLIDER_PIXELS}px"


def _decimals(step: float) -> int:
    """Number of decimals needed to show multiples of ``step`` (at most 6)."""
    text = np.format_float_positional(float(step), trim="-")
    return min(6, len(text.split(".")[1])) if "." in text else 0


def slider(name, value, min, max, step, *, kind="float", description=None, continuous_update=True):
    """A float or integer slider for one parameter of a figure.

    Parameters
    ----------
    name : str
        Name of the parameter; the label shown when ``description`` is omitted.
    value, min, max, step : float or int
        Initial value, bounds and step, with ``min <= value <= max`` and ``step > 0``
        (integers when ``kind="int"``).
    kind : {"float", "int"}, default "float"
        A ``FloatSlider`` or an ``IntSlider``.
    description : str, optional
        Label shown next to the slider, in a column of fixed width (:data:`DESCRIPTION_WIDTH`)
        so that the tracks of one panel line up.
    continuous_update : bool, default True
        Whether a callback runs while the slider is dragged (True) or only when it
        is released (False).

    Returns
    -------
    ipywidgets.FloatSlider or ipywidgets.IntSlider

    Raises
    ------
    ValueError
        On an unknown kind, a non-finite or non-integer number, ``min > max``,
        ``value`` outside ``[min, max]`` or ``step <= 0``.
    """
    if kind not in ("float", "int"):
        raise ValueError(f"kind must be 'float' or 'int', got {kind!r}")
    numbers = {"value": value, "min": min, "max": max, "step": step}
    for key, x in numbers.items():
        if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not np.isfinite(x):
            raise ValueError(f"slider {name!r}: {key} must be a finite number, got {x!r}")
        if kind == "int" and float(x) != int(x):
            raise ValueError(f"slider {name!r}: {key} must be an integer for kind='int', got {x!r}")
    if min > max:
        raise ValueError(f"slider {name!r}: min = {min} exceeds max = {max}")
    if not min <= value <= max:
        raise ValueError(f"slider {name!r}: value = {value} is outside [{min}, {max}]")
    if not step > 0:
        raise ValueError(f"slider {name!r}: step must be positive, got {step}")
    common = {
        "description": str(name) if description is None else str(description),
        "continuous_update": bool(continuous_update),
        "style": {"description_width": DESCRIPTION_WIDTH},
        "layout": ipywidgets.Layout(width=SLIDER_WIDTH, max_width="100%"),
    }
    if kind == "int":
        return ipywidgets.IntSlider(value=int(value), min=int(min), max=int(max), step=int(step), **common)
    return ipywidgets.FloatSlider(
        value=float(value), min=float(min), max=float(max), step=float(step),
        readout_format=f".{_decimals(step)}f", **common,
    )


class Panel(ipywidgets.VBox):
    """The box of an interactive figure; displayed, it also carries a static PNG of the figure.

    Its MIME bundle holds the widget view and, for viewers that cannot show the widget, the
    figure's last PNG (``image/png`` with its size in CSS pixels as metadata).
    """

    def __init__(self, children, interactive):
        super().__init__(children)
        self._interactive = interactive

    def _repr_mimebundle_(self, **kwargs):
        bundle = super()._repr_mimebundle_(**kwargs)
        png = self._interactive.png
        if bundle is None or not png:
            return bundle
        data, metadata = (bundle if isinstance(bundle, tuple) else (bundle, {}))
        data = dict(data)
        metadata = dict(metadata or {})
        width, height = self._interactive.css_size
        data["image/png"] = base64.b64encode(png).decode("ascii")
        metadata["image/png"] = {"width": width, "height": height}
        return data, metadata


class Interactive:
    """A figure, its sliders and the callback between them (made by :func:`interactive_figure`).

    Attributes
    ----------
    figure : object
        The updatable figure (``figure.fig``, ``figure.update(**kwargs)``).
    compute : callable
        ``compute(**slider_values) -> dict`` of keyword arguments for ``figure.update``;
        an optional key ``"_text"`` is shown in :attr:`label`.
    sliders : dict of str to ipywidgets widget
        The sliders, by the keyword name that ``compute`` receives.
    label : ipywidgets.HTML
        Shows the last ``"_text"``, wrapped over as many lines as it needs.
    text : str
        The last ``"_text"`` (empty until compute gives one).
    view : ipywidgets.Image or ipympl canvas
        Where the figure is shown: a PNG drawn at :data:`PIXEL_RATIO` times the figure's dpi,
        shown at the figure's size in CSS pixels (:attr:`css_size`) at most.
    png : bytes
        The last PNG drawn (empty with a live canvas).
    css_size : tuple of int
        The figure's width and height in CSS pixels, ``figsize * dpi``.
    output : ipywidgets.Output
        Receives what ``compute`` prints and, in a notebook, the traceback of an error
        raised during a slider move.
    widget : Panel
        The sliders, the label, the view and the output, ready to display (an
        ``ipywidgets.VBox`` whose output also holds a static PNG of the figure).
    callback : callable
        The observer attached to the ``value`` of every slider.
    timings : collections.deque of float
        Seconds taken by the last updates (compute, figure update and redraw).
    """

    def __init__(self, figure, compute: Callable, sliders: Mapping, *, continuous_update=None):
        if not (hasattr(figure, "fig") and callable(getattr(figure, "update", None))):
            raise ValueError("figure must be an updatable figure with .fig and .update(...), as made by course.plots")
        if not callable(compute):
            raise ValueError(f"compute must be callable, got {type(compute).__name__}")
        if not isinstance(sliders, Mapping):
            raise ValueError(f"sliders must be a dict of name -> widget, got {type(sliders).__name__}")
        for name, widget in sliders.items():
            if not (isinstance(name, str) and name.isidentifier()):
                raise ValueError(f"slider names must be valid keyword names, got {name!r}")
            if not (hasattr(widget, "value") and hasattr(widget, "observe")):
                raise ValueError(f"slider {name!r} must be an ipywidgets value widget, got {type(widget).__name__}")
        self.figure = figure
        self._agg = None  # the Agg canvas that draws the PNG, made at the first redraw
        self.compute = compute
        self.sliders = dict(sliders)
        self._signature = inspect.signature(figure.update)
        self._muted = False
        self.timings = deque(maxlen=1000)
        if continuous_update is not None:
            for widget in self.sliders.values():
                widget.continuous_update = bool(continuous_update)

        canvas = figure.fig.canvas
        self._live = isinstance(canvas, ipywidgets.DOMWidget)  # ipympl
        self.text = ""
        if self._live:
            self.view = canvas
        else:
            # sized to the figure by each redraw (_fit_view); narrower output areas shrink it
            self.view = ipywidgets.Image(format="png", layout=ipywidgets.Layout(height="auto", max_width="100%"))
            import matplotlib.pyplot as plt  # only to stop pyplot from showing a static copy

            plt.close(figure.fig)
        self.label = ipywidgets.HTML(layout=ipywidgets.Layout(max_width=SLIDER_WIDTH))
        self.output = ipywidgets.Output()
        self.widget = Panel([*self.sliders.values(), self.label, self.view, self.output], self)
        self.callback = self._on_change
        for widget in self.sliders.values():
            widget.observe(self.callback, names="value")
        self._apply()

    def _on_change(self, change) -> None:
        if self._muted:
            return
        if get_ipython() is not None:  # outside a notebook there is nothing to clear
            self.output.clear_output(wait=True)
        with self.output:  # in a notebook, an error is shown here instead of lost
            self._apply()

    def values(self) -> dict:
        """Current slider values, by name."""
        return {name: widget.value for name, widget in self.sliders.items()}

    def update(self, **values) -> float:
        """Set slider values and refresh the figure once, as a slider move would.

        Parameters
        ----------
        **values
            New values by slider name; the other sliders keep theirs.

        Returns
        -------
        float
            Seconds spent computing, updating the artists and redrawing.

        Raises
        ------
        ValueError
            On an unknown name or a value outside a slider's bounds.
        """
        unknown = sorted(set(values) - set(self.sliders))
        if unknown:
            raise ValueError(f"unknown slider name(s) {unknown}; the sliders are {sorted(self.sliders)}")
        for name, value in values.items():
            widget = self.sliders[name]
            if isinstance(widget, ipywidgets.IntSlider) and float(value) != int(value):
                raise ValueError(f"slider {name!r} takes integers, got {value!r}")
            lo, hi = getattr(widget, "min", None), getattr(widget, "max", None)
            if lo is not None and hi is not None and not lo <= value <= hi:
                raise ValueError(f"slider {name!r}: value {value!r} is outside [{lo}, {hi}]")
        self._muted = True  # one refresh for all the changes, not one per slider
        try:
            for name, value in values.items():
                self.sliders[name].value = value
        finally:
            self._muted = False
        return self._apply()

    def _apply(self) -> float:
        start = time.perf_counter()
        result = self.compute(**self.values())
        if not isinstance(result, Mapping):
            raise ValueError(f"compute must return a dict of keyword arguments for figure.update, got {type(result).__name__}")
        kwargs = dict(result)
        text = kwargs.pop("_text", None)
        try:
            self._signature.bind(**kwargs)
        except TypeError as exc:
            raise ValueError(f"compute returned {sorted(kwargs)}, which figure.update does not accept: {exc}") from None
        self.figure.update(**kwargs)
        if text is not None:
            self.text = str(text)
            # a block that wraps (a Label cuts its text at the end of one line)
            self.label.value = ('<div style="white-space: normal; line-height: 1.4; overflow-wrap: anywhere;">'
                                f"{html.escape(self.text)}</div>")
        self._redraw()
        elapsed = time.perf_counter() - start
        self.timings.append(elapsed)
        return elapsed

    @property
    def css_size(self) -> tuple[int, int]:
        """The figure's width and height in CSS pixels, ``figsize * dpi`` ((0, 0) for a figure without a size)."""
        fig = self.figure.fig
        if not hasattr(fig, "get_size_inches"):
            return 0, 0
        width, height = fig.get_size_inches() * fig.dpi
        return int(round(width)), int(round(height))

    @property
    def png(self) -> bytes:
        """The last PNG drawn (empty with a live canvas)."""
        return b"" if self._live else bytes(self.view.value)

    def _fit_view(self) -> None:
        """Size the text and the image to the figure, which may be resized after the panel is built.

        Setting a trait to its current value sends nothing to the browser.
        """
        width, height = self.css_size
        self.label.layout.max_width = f"{max(width, _SLIDER_PIXELS)}px"
        if not self._live:                        # at most the figure's own size, never stretched
            self.view.width, self.view.height = str(width), str(height)
            self.view.layout.width = f"{width}px"

    def _redraw(self) -> None:
        self._fit_view()
        if self._live:
            self.figure.fig.canvas.draw_idle()
            return
        self.view.value = self._render_png()

    def _render_png(self) -> bytes:
        """The figure drawn at :data:`PIXEL_RATIO` times its dpi, as PNG bytes.

        The pixels are those of ``fig.savefig(format="png", dpi=PIXEL_RATIO * fig.dpi)`` with the
        default savefig settings, obtained faster: the figure is drawn by one
        :class:`course.render.PanelCanvas` kept for the panel (its renderer keeps the glyph
        images of the texts it drew, and matplotlib's cache of text sizes, from one move to the
        next, where ``savefig`` starts a new renderer each time), and the pixels are written by
        :func:`png_from_rgba` instead of Pillow's adaptive PNG filters, which take about three
        times longer for the same size.  The figure keeps its own canvas and dpi.
        """
        fig = self.figure.fig
        if not isinstance(fig, Figure):                     # any other figure object: its savefig
            buffer = io.BytesIO()
            fig.savefig(buffer, format="png", dpi=PIXEL_RATIO * fig.dpi)
            return buffer.getvalue()
        own_canvas, dpi = fig.canvas, fig.dpi
        if self._agg is None or self._agg.figure is not fig:
            self._agg = PanelCanvas(fig)                    # which makes itself fig.canvas ...
            fig.set_canvas(own_canvas)                      # ... until the figure gets its own back
        try:
            fig.set_canvas(self._agg)
            fig.dpi = PIXEL_RATIO * dpi
            self._agg.draw()
            return png_from_rgba(np.asarray(self._agg.buffer_rgba()))
        finally:
            fig.dpi = dpi
            fig.set_canvas(own_canvas)

    def _repr_mimebundle_(self, **kwargs):
        return self.widget._repr_mimebundle_(**kwargs)


def interactive_figure(figure, compute, sliders, *, continuous_update=None) -> Interactive:
    """Wire sliders to an updatable figure.

    Parameters
    ----------
    figure : object
        A figure of :mod:`course.plots` (any object with ``fig`` and ``update(...)``).
    compute : callable
        Called as ``compute(**values)`` with the current value of every slider; returns
        a dict of keyword arguments for ``figure.update``, plus optionally ``"_text"``,
        a text shown in a label under the sliders.
    sliders : dict of str to ipywidgets widget
        The sliders (see :func:`slider`), keyed by the names ``compute`` expects.
    continuous_update : bool, optional
        Overrides the ``continuous_update`` of every slider; each keeps its own when None.

    Returns
    -------
    Interactive
        ``.widget`` to display, ``.update(**values)`` to move sliders from code (returns
        the elapsed seconds), ``.callback`` the slider observer.  The figure is drawn
        once with the initial slider values.

    Raises
    ------
    ValueError
        On a figure without ``update``, a non-callable compute, a slider that is not
        a widget, or a compute result that ``figure.update`` does not accept.
    """
    return Interactive(figure, compute, sliders, continuous_update=continuous_update)
