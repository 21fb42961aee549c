"""The standard figures of the course, each one updatable in place.

A notebook slider must refresh its figure in well under a tenth of a second, so
the figures below are never rebuilt on a parameter change.  Each function draws
its figure once, with matplotlib's object-oriented API, and returns a small
object holding ``fig``, ``ax`` and the named ``artists``; its ``update(...)``
method hands new data to those artists (``set_verts``, ``set_data``,
``set_array``, ``set_UVC``, ``set_segments`` ...) and rescales the axes, after
which one ``fig.canvas.draw()`` (or ``draw_idle()``) shows the change.

Figures
-------
- :func:`return_law` -- the law of the return W (Definitions 1.16 and 1.17) as
  bars, with its mean, value at risk and CVaR;
- :func:`grid_world` -- a grid such as the windy hike of Example 1.4, with values,
  a policy as arrows, the pit, the exit, the start, the sink and trajectories;
- :func:`heatmap` -- a value or a policy as a function of time and state;
- :func:`curves` -- learning or regret curves with confidence bands, and the
  helper :func:`confidence_band` that computes such bands from samples.

pyplot is used only to create a figure when no ``ax`` is given.
"""

from __future__ import annotations

from collections.abc import Mapping
from statistics import NormalDist

import matplotlib as mpl
import numpy as np
from matplotlib import patheffects
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

__all__ = [
    "UpdatableFigure",
    "ReturnLawFigure",
    "GridWorldFigure",
    "HeatmapFigure",
    "CurvesFigure",
    "return_law",
    "grid_world",
    "heatmap",
    "curves",
    "confidence_band",
    "DEFAULT_ACTION_VECTORS",
]

#: Displacement (dx, dy) of the actions N, S, E, W (indices 0, 1, 2, 3) on a grid
#: whose first row is at the bottom: north increases the row, east the column.
DEFAULT_ACTION_VECTORS = np.array([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])

#: Tolerance on the total mass of a law.
_MASS_TOL = 1e-9


# --------------------------------------------------------------------------- shared helpers


def _new_axes(ax, figsize):
    """The root figure and the axes to draw on; a new pyplot figure when ``ax`` is None."""
    if ax is None:
        import matplotlib.pyplot as plt  # only to create a figure

        fig, ax = plt.subplots(figsize=figsize)
        return fig, ax
    fig = ax.figure
    return getattr(fig, "figure", fig), ax  # a subfigure's root figure owns the canvas


def _float_array(x, what: str, *, allow_nan: bool = False) -> np.ndarray:
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a numeric array: {exc}") from None
    bad = np.isinf(arr) if allow_nan else ~np.isfinite(arr)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{what} has a non-finite entry {arr[idx]} at index {idx}")
    return arr


def _integer_array(x, what: str) -> np.ndarray:
    """An int64 copy of ``x``; its entries must be whole numbers."""
    arr = np.asarray(x)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{what} must hold integers, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr) | (arr != np.round(arr))
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{what} must hold integers, got {arr[idx]} at index {idx}")
    return arr.astype(np.int64)


def _check_shape(arr: np.ndarray, shape: tuple, what: str) -> None:
    if arr.shape != tuple(shape):
        raise ValueError(f"{what} has shape {arr.shape}, expected {tuple(shape)}")


def _padded_limits(lo: float, hi: float, frac: float = 0.05) -> tuple[float, float]:
    """Limits of an axis showing [lo, hi] with a margin; a degenerate range gets width 1."""
    if not hi > lo:
        half = 0.5 * max(1.0, abs(lo))
        return lo - half, hi + half
    pad = frac * (hi - lo)
    return lo - pad, hi + pad


def _cell_mesh(ax, x0: float, y0: float, values: np.ndarray, **kwargs):
    """A QuadMesh of unit cells colored by ``values`` (shape (ny, nx)).

    Cell ``values[i, j]`` spans [x0 + j, x0 + j + 1] x [y0 + i, y0 + i + 1], so the
    first row is at the bottom.  Drawn without antialiasing and without edges: the
    same look as ``imshow(..., interpolation="nearest")`` but much cheaper to redraw
    at a high dpi, since nothing is resampled.  ``kwargs`` go to ``ax.pcolormesh``.
    """
    ny, nx = values.shape
    return ax.pcolormesh(
        x0 + np.arange(nx + 1.0), y0 + np.arange(ny + 1.0), values,
        shading="flat", antialiased=False, edgecolors="none", **kwargs,
    )


class UpdatableFigure:
    """A drawn figure whose artists are changed in place by :meth:`update`.

    Attributes
    ----------
    fig : matplotlib.figure.Figure
        The root figure (its ``canvas`` redraws everything).
    ax : matplotlib.axes.Axes
        The axes holding the artists.
    artists : dict of str to matplotlib artist
        The artists that :meth:`update` changes, by name.
    """

    def __init__(self, fig, ax, artists: dict):
        self.fig = fig
        self.ax = ax
        self.artists = artists
        self.held_limits = {"x": None, "y": None}
        self._fitted_limits = None  # (x_lo, x_hi, y_lo, y_hi) fitted to the data by the last update

    def update(self, *args, **kwargs) -> None:  # pragma: no cover - every subclass overrides it
        raise NotImplementedError

    def hold_limits(self, xlim=None, ylim=None) -> None:
        """Keep the axis limits fixed from one update to the next, widened only to show all the data.

        By default each update fits the limits to the new data, so the axes move under the
        eye when a slider moves (and every tick label is laid out again, the most costly
        part of a redraw).  Held limits are kept as long as the data fits in them; data
        outside them widens them (an update never hides data).  Pass limits that cover the
        data of the whole slider range.

        Parameters
        ----------
        xlim, ylim : (float, float), optional
            ``(lo, hi)`` with ``lo < hi``, finite; None lets that axis follow the data.

        Raises
        ------
        ValueError
            On limits that are not two finite numbers with ``lo < hi``.
        """
        for axis, limits in (("x", xlim), ("y", ylim)):
            if limits is None:
                self.held_limits[axis] = None
                continue
            try:
                lo, hi = (float(v) for v in limits)
            except (TypeError, ValueError):
                raise ValueError(f"{axis}lim must be two numbers (lo, hi), got {limits!r}") from None
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"{axis}lim must be finite with lo < hi, got {limits!r}")
            self.held_limits[axis] = (lo, hi)
        self._set_limits(*(self._fitted_limits or (*self.ax.get_xlim(), *self.ax.get_ylim())))

    def _set_limits(self, x_lo, x_hi, y_lo, y_hi) -> None:
        """Show [x_lo, x_hi] x [y_lo, y_hi], the limits fitted to the data: held limits widened to them, if any."""
        self._fitted_limits = (x_lo, x_hi, y_lo, y_hi)
        for axis, lo, hi, setter in (("x", x_lo, x_hi, self.ax.set_xlim), ("y", y_lo, y_hi, self.ax.set_ylim)):
            held = self.held_limits[axis]
            setter(*((lo, hi) if held is None else (min(held[0], lo), max(held[1], hi))))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(artists={sorted(self.artists)})"


# --------------------------------------------------------------------------- return law


def _check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha must be a number in (0, 1], got {alpha!r}") from None
    if not 0.0 < a <= 1.0:  # also rejects nan
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    return a


def _law_arrays(law) -> tuple[np.ndarray, np.ndarray]:
    """Atoms and probabilities of a finitely supported law, checked (Definition 1.17)."""
    missing = [name for name in ("atoms", "probs", "mean", "quantile", "cvar") if not hasattr(law, name)]
    if missing:
        raise ValueError(
            f"law must be a Distribution-like object with atoms, probs, mean(), quantile() and cvar(); "
            f"{type(law).__name__} lacks {', '.join(missing)}"
        )
    atoms = _float_array(law.atoms, "law.atoms")
    probs = _float_array(law.probs, "law.probs")
    if atoms.ndim != 1 or atoms.shape != probs.shape or atoms.size == 0:
        raise ValueError(
            f"law.atoms and law.probs must be non-empty 1-d arrays of one length, "
            f"got shapes {atoms.shape} and {probs.shape}"
        )
    if np.any(np.diff(atoms) <= 0):
        i = int(np.argmax(np.diff(atoms) <= 0))
        raise ValueError(f"law.atoms must be strictly increasing, but atoms[{i}] = {atoms[i]} >= atoms[{i + 1}] = {atoms[i + 1]}")
    if np.any(probs < 0):
        i = int(np.argmax(probs < 0))
        raise ValueError(f"law.probs must be non-negative, got probs[{i}] = {probs[i]}")
    total = probs.sum()
    if abs(total - 1.0) > _MASS_TOL:
        raise ValueError(f"law.probs must sum to 1, got {total!r}")
    return atoms, probs


def _risk_marks(law, alpha: float) -> tuple[float, float, float]:
    """(mean, VaR_alpha, CVaR_alpha) of the law, from its own methods."""
    marks = (float(law.mean()), float(law.quantile(alpha)), float(law.cvar(alpha)))
    if not np.all(np.isfinite(marks)):
        raise ValueError(f"the law's mean, quantile({alpha}) and cvar({alpha}) must be finite, got {marks}")
    return marks


def _bar_width(atoms: np.ndarray) -> float:
    """A common bar width: 80 % of the smallest gap, so that bars never overlap.

    A bar thinner than a pixel stays visible through its edge line.
    """
    if atoms.size == 1:
        return 0.2 * max(1.0, abs(atoms[0]))
    return 0.8 * np.diff(atoms).min()


def _bar_verts(atoms: np.ndarray, probs: np.ndarray, width: float) -> np.ndarray:
    """Corners of the bars, shape (K, 4, 2): bottom-left, top-left, top-right, bottom-right."""
    left, right = atoms - 0.5 * width, atoms + 0.5 * width
    zero = np.zeros_like(probs)
    xs = np.stack([left, left, right, right], axis=1)
    ys = np.stack([zero, probs, probs, zero], axis=1)
    return np.stack([xs, ys], axis=-1)


class ReturnLawFigure(UpdatableFigure):
    """The bars of a return law with its mean, VaR and CVaR (made by :func:`return_law`).

    Attributes
    ----------
    artists : dict
        ``"bars"`` (a PolyCollection, one rectangle per atom), ``"mean"``, ``"var"``,
        ``"cvar"`` (vertical Line2D) and ``"legend"``.
    alpha : float
        The current risk level.
    """

    def __init__(self, fig, ax, artists, alpha: float):
        super().__init__(fig, ax, artists)
        self.alpha = alpha

    def update(self, law, alpha=None) -> None:
        """Show another law (any number of atoms) and optionally another risk level.

        Parameters
        ----------
        law : Distribution-like
            ``atoms`` (K,) strictly increasing, ``probs`` (K,) summing to 1, and the
            methods ``mean()``, ``quantile(tau)``, ``cvar(alpha)``.
        alpha : float in (0, 1], optional
            New risk level; the current one is kept when omitted.
        """
        alpha = self.alpha if alpha is None else _check_alpha(alpha)
        atoms, probs = _law_arrays(law)
        mean, var, cvar = _risk_marks(law, alpha)
        self.alpha = alpha
        width = _bar_width(atoms)
        self.artists["bars"].set_verts(_bar_verts(atoms, probs, width))
        labels = (f"mean = {mean:.4g}", f"VaR({alpha:g}) = {var:.4g}", f"CVaR({alpha:g}) = {cvar:.4g}")
        legend_texts = self.artists["legend"].get_texts()
        for name, x, label, text in zip(("mean", "var", "cvar"), (mean, var, cvar), labels, legend_texts):
            self.artists[name].set_xdata([x, x])
            self.artists[name].set_label(label)
            text.set_text(label)
        if atoms.size == 1:
            lo, hi = _padded_limits(atoms[0], atoms[0])
        else:
            pad = 0.5 * width + 0.05 * (atoms[-1] - atoms[0])
            lo, hi = atoms[0] - pad, atoms[-1] + pad
        self._set_limits(lo, hi, 0.0, 1.45 * probs.max())  # headroom for the legend


def return_law(law, alpha=0.1, ax=None, title=None) -> ReturnLawFigure:
    """Draw a return law as bars with its mean, value at risk and CVaR.

    The law of the return W (Definition 1.17) is drawn as one bar of height
    ``probs[k]`` at each atom ``atoms[k]``.  Three vertical lines mark its mean, its
    alpha-quantile ``quantile(alpha)`` (the value at risk, the lower generalized
    inverse of Proposition 1.2) and ``cvar(alpha)``, the mean of the worst
    alpha-fraction of outcomes; the legend gives their values.  Gains are
    maximized, so the lower tail is the bad one.

    Parameters
    ----------
    law : Distribution-like
        Any object with ``atoms`` (K,) strictly increasing float64, ``probs`` (K,)
        non-negative and summing to 1, and the methods ``mean()``, ``quantile(tau)``
        and ``cvar(alpha)`` (for instance ``course.Distribution``).
    alpha : float in (0, 1], default 0.1
        Risk level of the VaR and the CVaR.
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure is created when omitted.
    title : str, optional
        Title of the axes.

    Returns
    -------
    ReturnLawFigure
        With ``fig``, ``ax``, ``artists`` (``"bars"``, ``"mean"``, ``"var"``,
        ``"cvar"``, ``"legend"``) and ``update(law, alpha=None)``, which accepts a law
        with a different number of atoms and rescales both axes.

    Raises
    ------
    ValueError
        If alpha is outside (0, 1] or the law is not a valid finitely supported law.
    """
    alpha = _check_alpha(alpha)
    _law_arrays(law)  # fail before any figure is created
    fig, ax = _new_axes(ax, (6.4, 4.0))
    bars = PolyCollection(np.zeros((0, 4, 2)), closed=True, facecolors="C0", edgecolors="C0", linewidths=0.5, alpha=0.75)
    ax.add_collection(bars, autolim=False)
    mean_line = ax.axvline(0.0, color="black", linestyle="-", linewidth=1.5)
    var_line = ax.axvline(0.0, color="C3", linestyle="--", linewidth=1.5)
    cvar_line = ax.axvline(0.0, color="C4", linestyle="-.", linewidth=1.5)
    legend = ax.legend(handles=[mean_line, var_line, cvar_line], labels=["mean", "VaR", "CVaR"], loc="upper right", fontsize="small")
    ax.set_xlabel("return W")
    ax.set_ylabel("probability")
    if title is not None:
        ax.set_title(title)
    artists = {"bars": bars, "mean": mean_line, "var": var_line, "cvar": cvar_line, "legend": legend}
    figure = ReturnLawFigure(fig, ax, artists, alpha)
    figure.update(law)
    return figure


# --------------------------------------------------------------------------- grid world


def _grid_shape(shape) -> tuple[int, int]:
    try:
        m, n = (int(k) for k in shape)
        ok = all(float(k) == int(k) for k in shape)
    except (TypeError, ValueError):
        raise ValueError(f"shape must be a pair (m, n) of positive integers, got {shape!r}") from None
    if not ok or m < 1 or n < 1:
        raise ValueError(f"shape must be a pair (m, n) of positive integers, got {shape!r}")
    return m, n


def _cells(cells, m: int, n: int, what: str) -> np.ndarray:
    """(k, 2) int array of 1-based (row, col) cells, all inside the m x n grid."""
    arr = np.asarray(cells)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{what} must be (row, col) cells, got an array of shape {np.shape(cells)}")
    arr = _integer_array(arr, what)
    outside = (arr[:, 0] < 1) | (arr[:, 0] > m) | (arr[:, 1] < 1) | (arr[:, 1] > n)
    if np.any(outside):
        row, col = arr[np.argmax(outside)]
        raise ValueError(f"{what} cell ({row}, {col}) is outside the {m} x {n} grid (rows 1..{m}, columns 1..{n})")
    return arr


def _action_table(action_vectors) -> np.ndarray:
    """(A, 2) float array of displacements; a row of nan marks an index that is no action."""
    if action_vectors is None:
        return DEFAULT_ACTION_VECTORS.copy()
    if isinstance(action_vectors, Mapping):
        keys = _integer_array(list(action_vectors.keys()), "action_vectors keys")
        if keys.size == 0 or keys.min() < 0:
            raise ValueError("action_vectors must map non-negative action indices to (dx, dy)")
        table = np.full((int(keys.max()) + 1, 2), np.nan)
        vectors = _float_array([action_vectors[k] for k in action_vectors], "action_vectors values")
        if vectors.shape != (keys.size, 2):
            raise ValueError(f"action_vectors values must be pairs (dx, dy), got shape {vectors.shape}")
        table[keys] = vectors
        return table
    table = _float_array(action_vectors, "action_vectors")
    if table.ndim != 2 or table.shape[1] != 2 or table.shape[0] == 0:
        raise ValueError(f"action_vectors must have shape (A, 2), got {table.shape}")
    return table


class GridWorldFigure(UpdatableFigure):
    """A grid world with values, a policy and trajectories (made by :func:`grid_world`).

    Attributes
    ----------
    artists : dict
        ``"values"`` (QuadMesh of m x n unit cells, array (m, n): ``values[row - 1,
        col - 1]`` colors the cell centered at (x, y) = (col, row), row 1 at the bottom;
        hidden until values are shown), ``"policy"`` (Quiver, one
        arrow per cell, masked where no arrow is drawn), ``"trajectories"``
        (LineCollection, one polyline per trajectory), ``"pit"`` (PolyCollection),
        ``"sink"`` (Rectangle or None), ``"labels"`` (dict of Text: ``"E"``, ``"S"``,
        ``"sink"``) and, once values are shown, ``"colorbar"``.
    shape : tuple of int
        (m, n).
    sink_center : tuple of float or None
        Where a trajectory entering the sink is drawn to, in (x, y) = (column, row) units.
    """

    def __init__(self, fig, ax, artists, *, shape, no_arrow, actions, sink_center, rng, jitter):
        super().__init__(fig, ax, artists)
        self.shape = shape
        self.sink_center = sink_center
        self._no_arrow = no_arrow  # (m, n) bool: pit cells and the exit
        self._actions = actions
        self._rng = rng
        self._jitter = jitter

    def update(self, values=None, policy=None, trajectories=None) -> None:
        """Replace the values, the policy or the trajectories; None keeps the current ones.

        Parameters
        ----------
        values : array_like, shape (m, n), optional
            ``values[row - 1, col - 1]`` colors cell (row, col); nan leaves a cell blank.
        policy : array_like of int, shape (m, n), optional
            Action index of each cell, drawn as an arrow; a negative entry (or a masked
            one) draws no arrow.
        trajectories : sequence of sequences of cells, optional
            Each trajectory is a sequence of (row, col) cells, ``None`` standing for the
            sink; pass ``[]`` to remove all trajectories.  A fresh jitter is drawn from
            the figure's generator, if it has one.
        """
        if values is not None:
            self._set_values(values)
        if policy is not None:
            self._set_policy(policy)
        if trajectories is not None:
            self._set_trajectories(trajectories)

    def _set_values(self, values) -> None:
        m, n = self.shape
        arr = _float_array(values, "values", allow_nan=True)
        _check_shape(arr, (m, n), "values")
        mesh = self.artists["values"]
        mesh.set_array(arr)
        finite = arr[np.isfinite(arr)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        mesh.set_clim(lo, hi if hi > lo else lo + 1e-12)
        if not mesh.get_visible():
            mesh.set_visible(True)
            self.artists["colorbar"] = self.fig.colorbar(mesh, ax=self.ax, shrink=0.8)

    def _set_policy(self, policy) -> None:
        m, n = self.shape
        mask = np.ma.getmaskarray(policy)
        pol = _integer_array(np.ma.filled(np.ma.asarray(policy), -1), "policy")
        _check_shape(pol, (m, n), "policy")
        n_actions = self._actions.shape[0]
        too_big = pol >= n_actions
        if np.any(too_big):
            i, j = np.argwhere(too_big)[0]
            raise ValueError(f"policy entry {pol[i, j]} at cell ({i + 1}, {j + 1}) is not an action index (0..{n_actions - 1})")
        hidden = mask | (pol < 0) | self._no_arrow
        vectors = self._actions[np.where(hidden, 0, pol)]  # (m, n, 2)
        unknown = ~hidden & np.isnan(vectors[..., 0])
        if np.any(unknown):
            i, j = np.argwhere(unknown)[0]
            raise ValueError(f"policy entry {pol[i, j]} at cell ({i + 1}, {j + 1}) has no entry in action_vectors")
        u = np.ma.masked_array(np.where(hidden, 0.0, vectors[..., 0]), mask=hidden)
        v = np.ma.masked_array(np.where(hidden, 0.0, vectors[..., 1]), mask=hidden)
        self.artists["policy"].set_UVC(u, v)

    def _trajectory_xy(self, trajectory, index: int) -> np.ndarray:
        """(L, 2) points (x, y) = (col, row) of one trajectory; None is the sink."""
        m, n = self.shape
        steps = list(trajectory)
        is_sink = np.array([step is None for step in steps], dtype=bool)
        if np.any(is_sink) and self.sink_center is None:
            raise ValueError(f"trajectory {index} enters the sink (None) but the figure draws no sink")
        cells = [(0, 0) if step is None else step for step in steps]
        xy = np.zeros((len(steps), 2))
        if len(steps):
            arr = np.asarray(cells)
            if arr.ndim != 2 or arr.shape[1] != 2:
                raise ValueError(f"trajectory {index} must be a sequence of (row, col) cells, got shape {arr.shape}")
            rc = _cells(arr[~is_sink], m, n, f"trajectory {index}")
            xy[~is_sink] = rc[:, ::-1]
            xy[is_sink] = self.sink_center
        return xy

    def _set_trajectories(self, trajectories) -> None:
        paths = [self._trajectory_xy(traj, k) for k, traj in enumerate(trajectories)]
        if self._rng is not None and paths:
            offsets = self._rng.uniform(-self._jitter, self._jitter, size=(len(paths), 2))
            paths = [p + o for p, o in zip(paths, offsets)]
        lines = self.artists["trajectories"]
        lines.set_segments(paths)
        lines.set_colors(mpl.colormaps["tab10"](np.arange(len(paths)) % 10))


def grid_world(
    shape,
    values=None,
    policy=None,
    *,
    pit=(),
    exit=None,
    start=None,
    sink_label="sink",
    action_vectors=None,
    trajectories=None,
    rng=None,
    jitter=0.15,
    ax=None,
    cmap="viridis",
) -> GridWorldFigure:
    """Draw a grid world such as the windy hike of Example 1.4.

    Cells are (row, col), 1-based, with row 1 at the bottom and column 1 on the left,
    as in Example 1.4; the cell (row, col) is centered at the point x = col, y = row.

    Parameters
    ----------
    shape : (int, int)
        (m, n): m rows and n columns.
    values : array_like, shape (m, n), optional
        ``values[row - 1, col - 1]`` colors cell (row, col) (a QuadMesh of unit cells,
        row 1 at the bottom, with a colorbar); nan leaves a cell blank.
    policy : array_like of int, shape (m, n), optional
        ``policy[row - 1, col - 1]`` is the action index chosen in that cell, drawn as an
        arrow along its displacement.  A negative or masked entry draws no arrow; the
        pit cells and the exit, where the action does not matter, never get one.
    pit : sequence of (row, col), optional
        Cells of the pit, drawn dark and hatched.
    exit, start : (row, col), optional
        Cells labeled "E" and "S".
    sink_label : str or None, default "sink"
        Text of the box drawn below the grid for the absorbing sink; None draws no sink.
    action_vectors : mapping or array_like of shape (A, 2), optional
        Displacement (dx, dy) of each action index, in (column, row) units; default
        :data:`DEFAULT_ACTION_VECTORS`, N, S, E, W = (0, 1), (0, -1), (1, 0), (-1, 0).
    trajectories : sequence of sequences of (row, col), optional
        Paths drawn as lines; an entry ``None`` stands for the sink.
    rng : numpy.random.Generator or int, optional
        Source of a small random offset of each trajectory (uniform in
        [-jitter, jitter]^2), to separate paths that share cells; no offset when None.
    jitter : float, default 0.15
        Half-width of the offset, in cell units.
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure is created when omitted.
    cmap : str or Colormap, default "viridis"
        Colormap of the values.

    Returns
    -------
    GridWorldFigure
        With ``fig``, ``ax``, ``artists`` and
        ``update(values=None, policy=None, trajectories=None)``.

    Raises
    ------
    ValueError
        On a bad shape, a cell outside the grid, an exit or start in the pit, an array
        of the wrong shape or a policy entry that is not an action.
    """
    m, n = _grid_shape(shape)
    pit_cells = _cells(pit, m, n, "pit")
    exit_cell = None if exit is None else _cells(exit, m, n, "exit")[0]
    start_cell = None if start is None else _cells(start, m, n, "start")[0]
    in_pit = np.zeros((m, n), dtype=bool)
    in_pit[pit_cells[:, 0] - 1, pit_cells[:, 1] - 1] = True
    for name, cell in (("exit", exit_cell), ("start", start_cell)):
        if cell is not None and in_pit[cell[0] - 1, cell[1] - 1]:
            raise ValueError(f"the {name} cell ({cell[0]}, {cell[1]}) is in the pit")
    actions = _action_table(action_vectors)
    jitter = float(jitter)
    if not jitter >= 0:
        raise ValueError(f"jitter must be non-negative, got {jitter!r}")
    if rng is not None and not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(rng)

    fig, ax = _new_axes(ax, (1.0 + 0.9 * n, 1.2 + 0.9 * m))
    mesh = _cell_mesh(ax, 0.5, 0.5, np.zeros((m, n)), cmap=cmap, zorder=0)  # cell (row, col) at (col, row)
    mesh.set_visible(False)

    xs, ys = np.arange(0.5, n + 1.0), np.arange(0.5, m + 1.0)
    borders = [np.array([[x, 0.5], [x, m + 0.5]]) for x in xs] + [np.array([[0.5, y], [n + 0.5, y]]) for y in ys]
    ax.add_collection(LineCollection(borders, colors="0.55", linewidths=0.6, zorder=1), autolim=False)

    rows, cols = pit_cells[:, 0].astype(float), pit_cells[:, 1].astype(float)
    squares = np.stack(
        [np.stack([cols - 0.5, cols - 0.5, cols + 0.5, cols + 0.5], axis=1),
         np.stack([rows - 0.5, rows + 0.5, rows + 0.5, rows - 0.5], axis=1)], axis=-1,
    ).reshape(-1, 4, 2)
    pit_art = PolyCollection(squares, closed=True, facecolors="0.2", edgecolors="0.6", hatch="//", linewidths=0.6, zorder=2)
    ax.add_collection(pit_art, autolim=False)

    col_grid, row_grid = np.meshgrid(np.arange(1, n + 1), np.arange(1, m + 1))
    hidden = np.ones((m, n), dtype=bool)
    quiver = ax.quiver(
        col_grid, row_grid, np.ma.masked_array(np.zeros((m, n)), mask=hidden),
        np.ma.masked_array(np.zeros((m, n)), mask=hidden),
        angles="xy", scale_units="xy", scale=1 / 0.6, pivot="middle",
        color="white", edgecolor="black", linewidth=0.6, width=0.012, zorder=4,
    )
    traj_art = LineCollection([], linewidths=1.6, alpha=0.7, zorder=3)
    ax.add_collection(traj_art, autolim=False)

    outline = [patheffects.withStroke(linewidth=2.5, foreground="black")]
    labels = {}
    for name, cell in (("E", exit_cell), ("S", start_cell)):
        if cell is not None:
            labels[name] = ax.text(
                cell[1] - 0.42, cell[0] + 0.42, name, ha="left", va="top", fontsize=11,
                fontweight="bold", color="white", path_effects=outline, zorder=5,
            )
    sink_box, sink_center, bottom = None, None, 0.5
    if sink_label is not None:
        cx = float(pit_cells[:, 1].mean()) if pit_cells.size else 0.5 * (n + 1)
        sink_center = (cx, -0.25)
        sink_box = Rectangle((cx - 0.8, -0.6), 1.6, 0.7, facecolor="0.2", edgecolor="black", linestyle="--", zorder=2)
        ax.add_patch(sink_box)
        labels["sink"] = ax.text(cx, -0.25, str(sink_label), ha="center", va="center", color="white", fontsize=10, zorder=5)
        bottom = -0.75

    ax.set_xlim(0.5, n + 0.5)
    ax.set_ylim(bottom, m + 0.5)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(1, n + 1))
    ax.set_yticks(np.arange(1, m + 1))
    ax.set_xlabel("column")
    ax.set_ylabel("row")
    for side in ("top", "right", "bottom", "left"):
        ax.spines[side].set_visible(False)
    ax.tick_params(length=0)

    no_arrow = in_pit.copy()
    if exit_cell is not None:
        no_arrow[exit_cell[0] - 1, exit_cell[1] - 1] = True
    artists = {"values": mesh, "policy": quiver, "trajectories": traj_art, "pit": pit_art, "sink": sink_box, "labels": labels}
    figure = GridWorldFigure(
        fig, ax, artists, shape=(m, n), no_arrow=no_arrow, actions=actions,
        sink_center=sink_center, rng=rng, jitter=jitter,
    )
    figure.update(values=values, policy=policy, trajectories=trajectories)
    return figure


# --------------------------------------------------------------------------- heatmap


def _discrete_style(lo: int, hi: int, cmap):
    """A colormap with one color per integer of [lo, hi] and the matching norm."""
    k = hi - lo + 1
    if cmap is None:
        cmap = "tab10" if k <= 10 else "tab20" if k <= 20 else "viridis"
    base = mpl.colormaps[cmap] if isinstance(cmap, str) else cmap
    if isinstance(base, ListedColormap) and k <= base.N:
        colors = ListedColormap(base.colors[:k])  # the first k colors of a qualitative map
    else:
        colors = base.resampled(k)
    return colors, BoundaryNorm(np.arange(lo - 0.5, hi + 1.0), k)


class HeatmapFigure(UpdatableFigure):
    """A (time, state) array as a grid of colored cells (made by :func:`heatmap`).

    Attributes
    ----------
    artists : dict
        ``"image"`` (QuadMesh of T x S unit cells holding ``array.T``, shape (S, T):
        ``array[t, s]`` colors the cell centered at (x, y) = (t, s), edges at -0.5,
        0.5, ..., T - 0.5 and -0.5, ..., S - 0.5) and ``"colorbar"``.  An update to
        another shape replaces the mesh by a new one.
    discrete : bool
        Whether the array is an integer policy with one color per value.
    """

    def __init__(self, fig, ax, artists, *, discrete, cmap):
        super().__init__(fig, ax, artists)
        self.discrete = discrete
        self._cmap = cmap
        self._range = None  # (lo, hi) of a discrete image

    def update(self, array) -> None:
        """Show another array, possibly of another shape; the colors are rescaled.

        On the same shape the data of ``artists["image"]`` is replaced; on another
        shape (a QuadMesh cannot change its shape) that mesh is removed and a new one,
        with the same colormap, norm and zorder, takes its place in ``artists["image"]``,
        the colorbar follows it and the axis limits become the new cell edges.

        Parameters
        ----------
        array : array_like, shape (T, S)
            ``array[t, s]``, time on the x axis and state on the y axis; integers when
            the figure is discrete.
        """
        arr = _check_heatmap_array(array, self.discrete)
        image = self.artists["image"]
        n_times, n_states = arr.shape
        if image.get_array().shape == (n_states, n_times):
            image.set_array(arr.T)
        else:
            image = self._replace_mesh(arr)
        if self.discrete:
            finite = arr[np.isfinite(arr)]
            lo, hi = (int(finite.min()), int(finite.max())) if finite.size else (0, 0)
            if (lo, hi) != self._range:
                self._range = (lo, hi)
                cmap, norm = _discrete_style(lo, hi, self._cmap)
                image.set_cmap(cmap)
                image.set_norm(norm)
                colorbar = self.artists["colorbar"]
                colorbar.update_normal(image)
                colorbar.set_ticks(np.arange(lo, hi + 1) if hi - lo < 12 else MaxNLocator(integer=True))
        else:
            finite = arr[np.isfinite(arr)]
            lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
            image.set_clim(lo, hi if hi > lo else lo + 1e-12)

    def _replace_mesh(self, arr: np.ndarray):
        """A new mesh of the shape of ``arr`` (T, S) in place of the old one, colorbar included."""
        old, colorbar = self.artists["image"], self.artists["colorbar"]
        old.remove()
        old.callbacks.disconnect(old.colorbar_cid)
        mesh = _cell_mesh(self.ax, -0.5, -0.5, arr.T, cmap=old.cmap, norm=old.norm, zorder=old.get_zorder())
        # what fig.colorbar does to its mappable: later set_clim / set_norm calls reach the colorbar
        mesh.colorbar, mesh.colorbar_cid = colorbar, mesh.callbacks.connect("changed", colorbar.update_normal)
        colorbar.update_normal(mesh)
        self.artists["image"] = mesh
        n_times, n_states = arr.shape
        self._set_limits(-0.5, n_times - 0.5, -0.5, n_states - 0.5)
        return mesh


def _check_heatmap_array(array, discrete: bool) -> np.ndarray:
    arr = _float_array(array, "array", allow_nan=not discrete)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"array must be a non-empty 2-d array (time, state), got shape {arr.shape}")
    if discrete:
        _integer_array(arr, "array of a discrete heatmap")
    return arr


def heatmap(array, *, xlabel, ylabel, ax=None, cmap=None, discrete=False, title=None) -> HeatmapFigure:
    """Draw a value or a policy against time and state.

    ``array[t, s]`` colors the unit cell centered at x = t, y = s (time on the x
    axis, state on the y axis, both 0-based as in the code: row t of a value array
    (H + 1, S) is the book's time t + 1), with a colorbar.  The cells are a QuadMesh
    (``artists["image"]``) holding ``array.T``, of shape (S, T).

    Parameters
    ----------
    array : array_like, shape (T, S)
        A value array (H + 1, S), a Q-slice, a policy (H, S) ...; nan is left blank
        in a continuous heatmap.
    xlabel, ylabel : str
        Axis labels, e.g. "time t" and "state s".
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure is created when omitted.
    cmap : str or Colormap, optional
        Default "viridis", or a qualitative map ("tab10", "tab20") when discrete.
    discrete : bool, default False
        For an integer policy: one color per integer value and integer colorbar ticks.
    title : str, optional
        Title of the axes.

    Returns
    -------
    HeatmapFigure
        With ``fig``, ``ax``, ``artists`` (``"image"``: the QuadMesh, array (S, T);
        ``"colorbar"``) and ``update(array)``.

    Raises
    ------
    ValueError
        If the array is not 2-d, has infinite entries, or is not integer when discrete.
    """
    arr = _check_heatmap_array(array, discrete)
    fig, ax = _new_axes(ax, (6.4, 4.0))
    n_times, n_states = arr.shape
    # cell (t, s) centered at (t, s); zorder 0, below lines and text, as an image would be
    image = _cell_mesh(ax, -0.5, -0.5, np.zeros((n_states, n_times)), cmap=None if discrete else (cmap or "viridis"), zorder=0)
    ax.set_aspect("auto")
    colorbar = fig.colorbar(image, ax=ax)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if title is not None:
        ax.set_title(title)
    figure = HeatmapFigure(fig, ax, {"image": image, "colorbar": colorbar}, discrete=bool(discrete), cmap=cmap)
    figure.update(arr)
    return figure


# --------------------------------------------------------------------------- curves


def _band_verts(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Polygons (k, 2T, 2): along the lower edge left to right, back along the upper edge."""
    k = lower.shape[0]
    xs = np.concatenate([x, x[::-1]])
    ys = np.concatenate([lower, upper[:, ::-1]], axis=1)
    return np.stack([np.broadcast_to(xs, (k, xs.size)), ys], axis=-1)


class CurvesFigure(UpdatableFigure):
    """Curves with optional confidence bands (made by :func:`curves`).

    Attributes
    ----------
    artists : dict
        ``"lines"`` (list of k Line2D), ``"bands"`` (one PolyCollection holding k
        polygons, empty when no band is shown) and ``"legend"`` (or None).
    x : ndarray, shape (T,)
        The current abscissas.
    """

    def __init__(self, fig, ax, artists, *, x, logx):
        super().__init__(fig, ax, artists)
        self.x = x
        self._logx = logx

    def update(self, means, lower=None, upper=None, *, x=None) -> None:
        """Replace the curves and their bands (no band is shown when none is given).

        Parameters
        ----------
        means : array_like, shape (k, T) or (T,)
            The same number k of curves as when the figure was made.
        lower, upper : array_like, shape (k, T), optional
            Both or neither.
        x : array_like, shape (T,), optional
            New abscissas, needed when T changes.
        """
        x = self.x if x is None else _check_x(x, self._logx)
        means, lower, upper = _check_curves(x, means, lower, upper)
        lines = self.artists["lines"]
        if means.shape[0] != len(lines):
            raise ValueError(f"means has {means.shape[0]} curves, but the figure was made with {len(lines)}")
        self.x = x
        for line, y in zip(lines, means):
            line.set_data(x, y)
        bands = self.artists["bands"]
        if lower is None:
            bands.set_verts(np.zeros((0, 4, 2)))
            lo, hi = means.min(), means.max()
        else:
            bands.set_verts(_band_verts(x, lower, upper), closed=True)
            lo, hi = min(means.min(), lower.min()), max(means.max(), upper.max())
        if self._logx or x.max() > x.min():
            x_lo, x_hi = x.min(), x.max()
        else:
            x_lo, x_hi = _padded_limits(x.min(), x.max())
        self._set_limits(x_lo, x_hi, *_padded_limits(float(lo), float(hi)))


def _check_x(x, logx: bool) -> np.ndarray:
    x = _float_array(x, "x")
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"x must be a non-empty 1-d array, got shape {x.shape}")
    if logx and np.any(x <= 0):
        raise ValueError(f"x must be positive with logx=True, got min(x) = {x.min()}")
    return x


def _check_curves(x, means, lower, upper):
    means = _float_array(means, "means")
    if means.ndim == 1:
        means = means[None, :]
    if means.ndim != 2 or means.shape[1] != x.size:
        raise ValueError(f"means must have shape (k, {x.size}) to match x, got {np.shape(means)}")
    if (lower is None) != (upper is None):
        raise ValueError("lower and upper must be given together")
    if lower is not None:
        lower, upper = _float_array(lower, "lower"), _float_array(upper, "upper")
        lower = lower[None, :] if lower.ndim == 1 else lower
        upper = upper[None, :] if upper.ndim == 1 else upper
        _check_shape(lower, means.shape, "lower")
        _check_shape(upper, means.shape, "upper")
        if np.any(lower > upper):
            i, j = np.argwhere(lower > upper)[0]
            raise ValueError(f"lower exceeds upper for curve {i} at index {j}: {lower[i, j]} > {upper[i, j]}")
    return means, lower, upper


def curves(x, means, lower=None, upper=None, labels=None, ax=None, xlabel=None, ylabel=None, logx=False) -> CurvesFigure:
    """Draw learning or regret curves with confidence bands.

    Parameters
    ----------
    x : array_like, shape (T,)
        Abscissas (episodes, rounds, sample sizes ...); positive when ``logx``.
    means : array_like, shape (k, T) or (T,)
        One curve per row.
    lower, upper : array_like, shape (k, T), optional
        Edges of the bands, both or neither; :func:`confidence_band` computes them
        from samples.
    labels : sequence of k str, optional
        Legend entries.
    ax : matplotlib.axes.Axes, optional
        Where to draw; a new figure is created when omitted.
    xlabel, ylabel : str, optional
        Axis labels.
    logx : bool, default False
        Logarithmic x axis.

    Returns
    -------
    CurvesFigure
        With ``fig``, ``ax``, ``artists`` (``"lines"``, ``"bands"``, ``"legend"``) and
        ``update(means, lower=None, upper=None, *, x=None)``.

    Raises
    ------
    ValueError
        On shapes that do not match, only one of lower and upper, lower > upper, or a
        non-positive x with ``logx``.
    """
    x = _check_x(x, logx)
    means_arr, _, _ = _check_curves(x, means, lower, upper)
    k = means_arr.shape[0]
    if labels is not None:
        labels = [str(label) for label in labels]
        if len(labels) != k:
            raise ValueError(f"labels has {len(labels)} entries for {k} curves")
    fig, ax = _new_axes(ax, (6.4, 4.0))
    colors = [f"C{i % 10}" for i in range(k)]
    lines = [ax.plot(x, np.zeros_like(x), color=c, linewidth=1.6, label=None if labels is None else labels[i])[0] for i, c in enumerate(colors)]
    bands = PolyCollection(np.zeros((0, 4, 2)), closed=True, facecolors=colors, edgecolors="none", alpha=0.25)
    ax.add_collection(bands, autolim=False)
    if logx:
        ax.set_xscale("log")
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    if ylabel is not None:
        ax.set_ylabel(ylabel)
    legend = ax.legend(loc="upper left", fontsize="small") if labels is not None else None
    figure = CurvesFigure(fig, ax, {"lines": lines, "bands": bands, "legend": legend}, x=x, logx=bool(logx))
    figure.update(means, lower, upper)
    return figure


def confidence_band(samples, level=0.95, axis=0):
    """Mean and CLT confidence band of i.i.d. samples along one axis.

    The band is ``mean +/- z * s / sqrt(n)`` where ``s`` is the sample standard
    deviation (ddof = 1), ``n`` the number of samples and ``z`` the
    ``(1 + level) / 2`` quantile of the standard normal law (from
    ``statistics.NormalDist``, accurate to double precision).  It is an asymptotic
    interval, justified by the central limit theorem.

    Parameters
    ----------
    samples : array_like, shape (..., n, ...)
        Samples along ``axis`` (for instance (n_runs, k, T) for k learning curves).
    level : float in (0, 1), default 0.95
        Nominal coverage.
    axis : int, default 0
        The axis of the samples, removed from the outputs.

    Returns
    -------
    mean, lower, upper : ndarray
        Each with the shape of ``samples`` without ``axis``.

    Raises
    ------
    ValueError
        If level is outside (0, 1), fewer than 2 samples are given, or a sample is not finite.
    """
    try:
        level_f = float(level)
    except (TypeError, ValueError):
        raise ValueError(f"level must be a number in (0, 1), got {level!r}") from None
    if not 0.0 < level_f < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    x = _float_array(samples, "samples")
    if x.ndim == 0:
        raise ValueError("samples must have at least one axis")
    try:
        n = x.shape[axis]
    except IndexError:
        raise ValueError(f"axis {axis} is out of range for samples of shape {x.shape}") from None
    if n < 2:
        raise ValueError(f"a confidence band needs at least 2 samples along axis {axis}, got {n}")
    mean = x.mean(axis=axis)
    half = NormalDist().inv_cdf(0.5 + 0.5 * level_f) * x.std(axis=axis, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half
