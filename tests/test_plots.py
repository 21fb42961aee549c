"""Tests of course.plots: every figure draws, holds exactly the data it was given,
and its update() replaces that data in place."""

import math
import statistics

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from matplotlib.collections import QuadMesh  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from course import plots  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


class HandLaw:
    """A finitely supported law whose functionals follow the definitions literally.

    quantile(tau) = inf{x : F(x) >= tau} (Proposition 1.2), found by scanning the atoms;
    cvar(alpha) = (1/alpha) * integral_0^alpha F^{-1}(u) du, the quantile function being
    constant equal to atoms[k] on (F(atoms[k-1]), F(atoms[k])], so the integral is a sum
    of atoms times the length of their piece inside (0, alpha).
    """

    def __init__(self, atoms, probs):
        self.atoms = np.asarray(atoms, dtype=float)
        self.probs = np.asarray(probs, dtype=float)

    def mean(self):
        return sum(x * p for x, p in zip(self.atoms, self.probs))

    def quantile(self, tau):
        cum = 0.0
        for x, p in zip(self.atoms, self.probs):
            cum += p
            if cum >= tau - 1e-12:
                return x
        return self.atoms[-1]

    def cvar(self, alpha):
        total, below = 0.0, 0.0
        for x, p in zip(self.atoms, self.probs):
            piece = max(0.0, min(below + p, alpha) - below)
            total += x * piece
            below += p
        return total / alpha


def bar_data(bars):
    """Centers, heights and widths of the rectangles of a PolyCollection."""
    verts = np.array([path.vertices[:4] for path in bars.get_paths()])
    xs, ys = verts[..., 0], verts[..., 1]
    return xs.mean(axis=1), ys.max(axis=1) - ys.min(axis=1), xs.max(axis=1) - xs.min(axis=1), ys.min(axis=1)


def arrows(quiver, shape):
    """(U, V) of a Quiver as masked arrays of the grid shape (hidden arrows masked)."""
    mask = np.broadcast_to(quiver.Umask, np.shape(quiver.U))  # Umask is False when nothing is hidden
    u = np.ma.masked_array(quiver.U, mask=mask).reshape(shape)
    v = np.ma.masked_array(quiver.V, mask=mask).reshape(shape)
    return u, v


def line_x(line):
    xs = np.asarray(line.get_xdata(), dtype=float)
    assert np.all(xs == xs[0])
    return xs[0]


def mesh_edges(mesh):
    """Cell edges (x of the columns, y of the rows) of a rectilinear QuadMesh.

    ``get_coordinates()`` is (ny + 1, nx + 1, 2): the corners of cell ``array[i, j]``
    are the points [i:i+2, j:j+2]; every row of corners must share the same x and
    every column the same y.
    """
    coords = mesh.get_coordinates()
    xs, ys = coords[0, :, 0], coords[:, 0, 1]
    np.testing.assert_array_equal(coords[..., 0], np.broadcast_to(xs, coords.shape[:2]))
    np.testing.assert_array_equal(coords[..., 1], np.broadcast_to(ys[:, None], coords.shape[:2]))
    return xs, ys


def pixel_rgba(fig, ax, x, y):
    """RGBA (0..1) of the rendered pixel at data point (x, y)."""
    fig.canvas.draw()
    buf = np.asarray(fig.canvas.buffer_rgba())
    px, py = ax.transData.transform((x, y))
    return buf[int(buf.shape[0] - py), int(px)] / 255.0


# --------------------------------------------------------------------------- return_law

SMALL = HandLaw([-1.0, 0.0, 2.0], [0.2, 0.5, 0.3])


def test_hand_law_functionals_by_hand():
    # mean = -0.2 + 0 + 0.6; F = 0.2, 0.7, 1: the 0.5-quantile is 0 and the 0.1-quantile is -1;
    # CVaR_0.5 = (0.2 * (-1) + 0.3 * 0) / 0.5 and CVaR_0.1 = -1 (all the mass below 0.1 is at -1).
    assert SMALL.mean() == pytest.approx(0.4)
    assert SMALL.quantile(0.5) == 0.0 and SMALL.quantile(0.1) == -1.0
    assert SMALL.cvar(0.5) == pytest.approx(-0.4)
    assert SMALL.cvar(0.1) == pytest.approx(-1.0)
    assert SMALL.cvar(1.0) == pytest.approx(0.4)


def test_return_law_holds_the_law_and_its_marks():
    fig = plots.return_law(SMALL, alpha=0.5, title="small law")
    fig.fig.canvas.draw()
    centers, heights, widths, bottoms = bar_data(fig.artists["bars"])
    np.testing.assert_allclose(centers, [-1.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(heights, [0.2, 0.5, 0.3], atol=1e-15)
    np.testing.assert_array_equal(bottoms, 0.0)
    assert np.all(widths > 0) and np.all(widths < 1.0)  # the gap between -1 and 0 is 1: no overlap
    assert line_x(fig.artists["mean"]) == pytest.approx(0.4)
    assert line_x(fig.artists["var"]) == pytest.approx(0.0)
    assert line_x(fig.artists["cvar"]) == pytest.approx(-0.4)
    texts = [t.get_text() for t in fig.artists["legend"].get_texts()]
    assert texts == ["mean = 0.4", "VaR(0.5) = 0", "CVaR(0.5) = -0.4"]
    assert fig.ax.get_title() == "small law"
    lo, hi = fig.ax.get_xlim()
    assert lo < -1.0 and hi > 2.0
    assert fig.ax.get_ylim()[1] > 0.5


def test_return_law_update_changes_number_of_atoms_and_alpha():
    fig = plots.return_law(SMALL, alpha=0.5)
    two = HandLaw([10.0, 30.0], [0.75, 0.25])
    fig.update(two, alpha=0.1)
    fig.fig.canvas.draw()
    centers, heights, _, _ = bar_data(fig.artists["bars"])
    np.testing.assert_allclose(centers, [10.0, 30.0])
    np.testing.assert_allclose(heights, [0.75, 0.25])
    assert line_x(fig.artists["mean"]) == pytest.approx(15.0)  # 7.5 + 7.5
    assert line_x(fig.artists["var"]) == 10.0
    assert line_x(fig.artists["cvar"]) == pytest.approx(10.0)
    assert fig.alpha == 0.1
    lo, hi = fig.ax.get_xlim()
    assert lo < 10.0 and hi > 30.0 and lo > -1.0  # rescaled to the new atoms
    assert fig.ax.get_ylim()[1] > 0.75

    rng = np.random.default_rng(3)
    atoms = np.sort(rng.choice(np.arange(-1000, 1000), 200, replace=False)) / 10.0
    probs = rng.random(200)
    probs /= probs.sum()
    big = HandLaw(atoms, probs)
    fig.update(big)  # alpha stays 0.1
    fig.fig.canvas.draw()
    centers, heights, widths, _ = bar_data(fig.artists["bars"])
    np.testing.assert_allclose(centers, atoms, atol=1e-9)
    np.testing.assert_allclose(heights, probs, atol=1e-15)
    assert np.all(centers[1:] - widths[1:] / 2 > centers[:-1] + widths[:-1] / 2)  # bars do not overlap
    assert line_x(fig.artists["var"]) == big.quantile(0.1)
    assert line_x(fig.artists["cvar"]) == pytest.approx(big.cvar(0.1))

    fig.update(HandLaw([5.0], [1.0]))  # a point mass
    centers, heights, widths, _ = bar_data(fig.artists["bars"])
    np.testing.assert_allclose(centers, [5.0])
    np.testing.assert_allclose(heights, [1.0])
    lo, hi = fig.ax.get_xlim()
    assert lo < 5.0 - widths[0] / 2 and hi > 5.0 + widths[0] / 2


@settings(max_examples=25, deadline=None)
@given(
    st.lists(st.integers(-50, 50), min_size=1, max_size=12, unique=True),
    st.floats(0.01, 1.0),
    st.integers(0, 2**31 - 1),
)
def test_return_law_marks_match_the_definitions(atoms, alpha, seed):
    atoms = np.sort(np.array(atoms, dtype=float))
    probs = np.random.default_rng(seed).dirichlet(np.ones(atoms.size))
    law = HandLaw(atoms, probs)
    fig = plots.return_law(law, alpha=alpha)
    centers, heights, _, _ = bar_data(fig.artists["bars"])
    np.testing.assert_allclose(centers, atoms, atol=1e-9)
    np.testing.assert_allclose(heights, probs, atol=1e-15)
    assert line_x(fig.artists["cvar"]) <= line_x(fig.artists["var"]) + 1e-12  # CVaR <= VaR
    assert line_x(fig.artists["cvar"]) <= line_x(fig.artists["mean"]) + 1e-9  # CVaR <= mean
    plt.close(fig.fig)


def test_held_limits_stay_while_the_data_fits_and_widen_to_show_all_of_it():
    fig = plots.return_law(HandLaw([1.0, 2.0], [0.5, 0.5]), alpha=0.5)
    fig.hold_limits(xlim=(-0.5, 10.5), ylim=(0.0, 1.5))
    assert fig.ax.get_xlim() == (-0.5, 10.5) and fig.ax.get_ylim() == (0.0, 1.5)
    fig.update(HandLaw([3.0, 4.0, 9.0], [0.2, 0.3, 0.5]))
    assert fig.ax.get_xlim() == (-0.5, 10.5) and fig.ax.get_ylim() == (0.0, 1.5)
    # a law beyond the held range widens it to the limits an unheld figure fits to that law
    wide = HandLaw([2.0, 14.0], [0.05, 0.95])
    fig.update(wide)
    free = plots.return_law(wide)
    free_lo, free_hi = free.ax.get_xlim()
    assert free_hi > 10.5
    assert fig.ax.get_xlim() == (min(-0.5, free_lo), free_hi)
    assert free.ax.get_ylim() == (0.0, pytest.approx(1.45 * 0.95)) and fig.ax.get_ylim() == (0.0, 1.5)
    centers, heights, widths, _ = bar_data(fig.artists["bars"])
    assert fig.ax.get_xlim()[1] > 14.0 + widths.max() / 2      # every bar is shown
    fig.update(HandLaw([5.0], [1.0]))                          # back inside: the held limits again
    assert fig.ax.get_xlim() == (-0.5, 10.5) and fig.ax.get_ylim() == (0.0, 1.5)
    fig.hold_limits(xlim=(-0.5, 10.5), ylim=(0.0, 1.0))         # a law taller than held: widened
    assert fig.ax.get_ylim() == (0.0, 1.45)
    fig.hold_limits()                                          # released: the limits follow the data
    single = plots.return_law(HandLaw([5.0], [1.0]))
    assert fig.ax.get_xlim() == single.ax.get_xlim() == (2.5, 7.5)
    assert fig.ax.get_ylim() == single.ax.get_ylim()


def test_held_limits_of_curves_and_heatmaps():
    x = np.arange(5.0)
    curves = plots.curves(x, np.stack([x, -x]))
    curves.hold_limits(ylim=(-10.0, 10.0))
    curves.update(np.stack([x / 2, -x / 2]))
    assert curves.ax.get_ylim() == (-10.0, 10.0)
    assert curves.ax.get_xlim() == (0.0, 4.0)                   # x still follows the data
    curves.update(np.stack([3 * x, -x]))
    assert curves.ax.get_ylim()[0] == -10.0 and curves.ax.get_ylim()[1] > 12.0
    heat = plots.heatmap(np.zeros((4, 3)), xlabel="t", ylabel="s")
    heat.hold_limits(xlim=(-0.5, 9.5))
    assert heat.ax.get_xlim() == (-0.5, 9.5) and heat.ax.get_ylim() == (-0.5, 2.5)
    heat.update(np.ones((2, 3)))                                # fewer weeks: the frame stays
    assert heat.ax.get_xlim() == (-0.5, 9.5)
    heat.update(np.ones((12, 5)))                               # more than held: widened, nothing hidden
    assert heat.ax.get_xlim() == (-0.5, 11.5) and heat.ax.get_ylim() == (-0.5, 4.5)


@pytest.mark.parametrize("limits, message", [
    ((1.0, 1.0), "lo < hi"), ((2.0, 1.0), "lo < hi"), ((0.0, np.inf), "finite"), ((0.0, np.nan), "finite"),
    ((1.0,), "two numbers"), ("ab", "two numbers"), (3.0, "two numbers"),
])
def test_hold_limits_rejects_bad_limits(limits, message):
    fig = plots.return_law(HandLaw([1.0], [1.0]))
    with pytest.raises(ValueError, match=message):
        fig.hold_limits(xlim=limits)
    with pytest.raises(ValueError, match="ylim"):
        fig.hold_limits(ylim=limits)


def test_return_law_draws_on_given_axes():
    fig, (ax1, ax2) = plt.subplots(1, 2)
    out = plots.return_law(SMALL, ax=ax2)
    assert out.ax is ax2 and out.fig is fig
    assert len(ax1.collections) == 0


def test_return_law_with_the_course_distribution():
    distribution = pytest.importorskip("course.distribution")
    law = distribution.Distribution([-1.0, 0.0, 2.0], [0.2, 0.5, 0.3])
    fig = plots.return_law(law, alpha=0.5)
    assert line_x(fig.artists["mean"]) == pytest.approx(0.4)
    assert line_x(fig.artists["var"]) == pytest.approx(0.0)
    assert line_x(fig.artists["cvar"]) == pytest.approx(-0.4)


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan"), "x"])
def test_return_law_rejects_alpha(alpha):
    with pytest.raises(ValueError, match="alpha"):
        plots.return_law(SMALL, alpha=alpha)
    fig = plots.return_law(SMALL)
    with pytest.raises(ValueError, match="alpha"):
        fig.update(SMALL, alpha=alpha)


@pytest.mark.parametrize(
    "law, message",
    [
        (HandLaw([0.0, 0.0], [0.5, 0.5]), "strictly increasing"),
        (HandLaw([1.0, 0.0], [0.5, 0.5]), "strictly increasing"),
        (HandLaw([0.0, 1.0], [0.5, 0.6]), "sum to 1"),
        (HandLaw([0.0, 1.0], [1.5, -0.5]), "non-negative"),
        (HandLaw([0.0, 1.0], [1.0]), "shapes"),
        (HandLaw([], []), "non-empty"),
        (HandLaw([0.0, np.inf], [0.5, 0.5]), "non-finite"),
        (object(), "atoms"),
    ],
)
def test_return_law_rejects_bad_laws(law, message):
    with pytest.raises(ValueError, match=message):
        plots.return_law(law)


# --------------------------------------------------------------------------- grid_world

M, N = 4, 6
PIT = [(1, c) for c in range(2, N)]
HIKE = dict(pit=PIT, exit=(1, N), start=(1, 1))


def test_grid_world_values_mesh_has_row_one_at_the_bottom():
    values = np.arange(M * N, dtype=float).reshape(M, N)
    values[2, 3] = np.nan  # cell (3, 4) left blank
    fig = plots.grid_world((M, N), values=values, **HIKE)
    mesh = fig.artists["values"]
    assert isinstance(mesh, QuadMesh) and mesh.get_zorder() == 0
    assert mesh.get_array().shape == (M, N)
    np.testing.assert_array_equal(mesh.get_array(), values)
    # values[i, j] spans x in [j + 0.5, j + 1.5] and y in [i + 0.5, i + 1.5]: cell (i + 1, j + 1) at (col, row)
    xs, ys = mesh_edges(mesh)
    np.testing.assert_array_equal(xs, np.arange(0.5, N + 1.0))
    np.testing.assert_array_equal(ys, np.arange(0.5, M + 1.0))
    # rendered color at the center of cells (row, col) = values[row - 1, col - 1]
    for row, col in [(1, 1), (M, 1), (M, N), (2, 3), (M, 2)]:
        expected = np.array(mesh.cmap(mesh.norm(values[row - 1, col - 1])))
        np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, col, row), expected, atol=2 / 255)
    np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, 4, 3), [1.0, 1.0, 1.0, 1.0])  # nan: the white background
    assert fig.ax.get_xlim() == (0.5, N + 0.5)
    assert fig.ax.get_ylim() == (-0.75, M + 0.5)  # down to the sink box
    assert fig.artists["colorbar"].mappable is mesh
    assert mesh.get_clim() == (0.0, M * N - 1.0)


def test_grid_world_policy_arrows_follow_action_vectors():
    rng = np.random.default_rng(0)
    policy = rng.integers(0, 4, size=(M, N))
    fig = plots.grid_world((M, N), policy=policy, **HIKE)
    fig.fig.canvas.draw()
    quiver = fig.artists["policy"]
    u, v = arrows(quiver, (M, N))
    x = np.asarray(quiver.X).reshape(M, N)
    y = np.asarray(quiver.Y).reshape(M, N)
    compass = {0: (0, 1), 1: (0, -1), 2: (1, 0), 3: (-1, 0)}  # N, S, E, W with row 1 at the bottom
    for i in range(M):
        for j in range(N):
            assert (x[i, j], y[i, j]) == (j + 1, i + 1)
            cell = (i + 1, j + 1)
            if cell in PIT or cell == (1, N):
                assert u.mask[i, j] and v.mask[i, j]  # no arrow in the pit or on the exit
            else:
                assert not u.mask[i, j]
                assert (u[i, j], v[i, j]) == compass[policy[i, j]]


def test_grid_world_custom_action_vectors_and_hidden_arrows():
    vectors = {0: (1.0, 1.0), 5: (-1.0, 0.0)}
    policy = np.array([[0, 5, -1], [5, 0, 0]])
    fig = plots.grid_world((2, 3), policy=policy, action_vectors=vectors, sink_label=None)
    u, v = arrows(fig.artists["policy"], (2, 3))
    assert u.mask[0, 2] and not u.mask[0, 0]
    assert (u[0, 0], v[0, 0]) == (1.0, 1.0) and (u[0, 1], v[0, 1]) == (-1.0, 0.0)
    assert fig.artists["sink"] is None and "sink" not in fig.artists["labels"]
    with pytest.raises(ValueError, match="no entry in action_vectors"):
        fig.update(policy=np.array([[0, 3, 0], [0, 0, 0]]))
    with pytest.raises(ValueError, match="not an action index"):
        fig.update(policy=np.array([[0, 6, 0], [0, 0, 0]]))
    array_vectors = plots.grid_world((2, 3), policy=policy[:, :1].repeat(3, 1) * 0 + 1, action_vectors=[[0, 1], [2, 0]])
    u, v = arrows(array_vectors.artists["policy"], (2, 3))
    assert np.all(u == 2.0) and np.all(v == 0.0) and not np.any(np.ma.getmaskarray(u))


def test_grid_world_labels_pit_and_sink():
    fig = plots.grid_world((M, N), **HIKE)
    fig.fig.canvas.draw()
    labels = fig.artists["labels"]
    assert labels["E"].get_text() == "E" and labels["S"].get_text() == "S"
    ex, ey = labels["E"].get_position()
    sx, sy = labels["S"].get_position()
    assert abs(ex - N) < 0.5 and abs(ey - 1) < 0.5  # inside cell (1, n)
    assert abs(sx - 1) < 0.5 and abs(sy - 1) < 0.5  # inside cell (1, 1)
    squares = np.array([p.vertices[:4] for p in fig.artists["pit"].get_paths()])
    centers = squares.mean(axis=1)  # (x, y) = (col, row)
    np.testing.assert_allclose(centers, [(c, r) for r, c in PIT])
    assert fig.artists["pit"].get_hatch()
    sink = fig.artists["sink"]
    assert sink.get_y() + sink.get_height() < 0.5  # below the grid
    assert labels["sink"].get_text() == "sink"
    assert plots.grid_world((M, N), sink_label="puits", **HIKE).artists["labels"]["sink"].get_text() == "puits"


def test_grid_world_trajectories_and_jitter():
    paths = [[(1, 1), (2, 1), (2, 2), (1, 2), None], [(1, 1), (2, 1), (3, 1)]]
    fig = plots.grid_world((M, N), trajectories=paths, **HIKE)
    segments = fig.artists["trajectories"].get_segments()
    assert len(segments) == 2
    np.testing.assert_array_equal(segments[1], [(1, 1), (1, 2), (1, 3)])  # (x, y) = (col, row)
    np.testing.assert_array_equal(segments[0][:4], [(1, 1), (1, 2), (2, 2), (2, 1)])
    np.testing.assert_allclose(segments[0][4], fig.sink_center)

    jittered = plots.grid_world((M, N), trajectories=paths, rng=7, jitter=0.2, **HIKE)
    for seg, exact in zip(jittered.artists["trajectories"].get_segments(), segments):
        offset = seg - exact
        assert np.all(np.abs(offset) <= 0.2)
        np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape))  # one shift per path
        assert np.any(offset != 0)

    fig.update(trajectories=[[(4, 6), (4, 5)]])
    np.testing.assert_array_equal(fig.artists["trajectories"].get_segments()[0], [(6, 4), (5, 4)])
    fig.update(trajectories=[])
    assert len(fig.artists["trajectories"].get_segments()) == 0
    fig.fig.canvas.draw()


def test_grid_world_update_replaces_values_and_policy():
    fig = plots.grid_world((M, N), **HIKE)
    assert not fig.artists["values"].get_visible() and "colorbar" not in fig.artists
    values = np.linspace(0, 1, M * N).reshape(M, N)
    policy = np.full((M, N), 2)
    fig.update(values=values, policy=policy)
    mesh = fig.artists["values"]
    assert mesh.get_visible() and fig.artists["colorbar"].mappable is mesh
    np.testing.assert_array_equal(mesh.get_array(), values)
    assert fig.artists["values"].get_clim() == (0.0, 1.0)
    u, _ = arrows(fig.artists["policy"], (M, N))
    assert u[M - 1, 0] == 1.0
    colorbar = fig.artists["colorbar"]
    fig.update(values=2 * values)
    assert fig.artists["values"] is mesh and fig.artists["colorbar"] is colorbar  # updated in place
    np.testing.assert_array_equal(mesh.get_array(), 2 * values)
    assert fig.artists["values"].get_clim() == (0.0, 2.0)
    u2, _ = arrows(fig.artists["policy"], (M, N))
    np.testing.assert_array_equal(np.ma.getmaskarray(u2), np.ma.getmaskarray(u))
    np.testing.assert_array_equal(u2.filled(np.nan), u.filled(np.nan))  # the policy was kept
    fig.fig.canvas.draw()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(shape=(0, 3)), "shape"),
        (dict(shape=(2,)), "shape"),
        (dict(shape=(M, N), values=np.zeros((N, M))), r"values has shape \(6, 4\)"),
        (dict(shape=(M, N), policy=np.zeros((M, N + 1), dtype=int)), "policy has shape"),
        (dict(shape=(M, N), policy=np.full((M, N), 0.5)), "integers"),
        (dict(shape=(M, N), pit=[(0, 2)]), r"pit cell \(0, 2\) is outside"),
        (dict(shape=(M, N), exit=(1, N + 1)), "exit cell"),
        (dict(shape=(M, N), pit=[(1, 1)], start=(1, 1)), "start cell .* is in the pit"),
        (dict(shape=(M, N), trajectories=[[(1, 1), (5, 1)]]), "trajectory 0 cell"),
        (dict(shape=(M, N), trajectories=[[(1, 1), None]], sink_label=None), "sink"),
        (dict(shape=(M, N), action_vectors=np.zeros((4, 3))), "action_vectors"),
    ],
)
def test_grid_world_rejects_bad_inputs(kwargs, message):
    with pytest.raises(ValueError, match=message):
        plots.grid_world(**kwargs)


# --------------------------------------------------------------------------- heatmap


def test_heatmap_puts_time_on_x_and_state_on_y():
    array = np.arange(12, dtype=float).reshape(3, 4)  # (T, S) = (3, 4)
    fig = plots.heatmap(array, xlabel="time t", ylabel="state s", title="V")
    image = fig.artists["image"]
    assert isinstance(image, QuadMesh) and image.get_zorder() == 0
    assert image.get_array().shape == (4, 3)  # (S, T)
    np.testing.assert_array_equal(image.get_array(), array.T)
    # array.T[s, t] spans x in [t - 0.5, t + 0.5] and y in [s - 0.5, s + 0.5]
    xs, ys = mesh_edges(image)
    np.testing.assert_array_equal(xs, [-0.5, 0.5, 1.5, 2.5])
    np.testing.assert_array_equal(ys, [-0.5, 0.5, 1.5, 2.5, 3.5])
    assert fig.ax.get_xlim() == (-0.5, 2.5) and fig.ax.get_ylim() == (-0.5, 3.5)
    for t, s in [(0, 0), (2, 0), (0, 3), (1, 2), (2, 3)]:
        expected = np.array(image.cmap(image.norm(array[t, s])))
        np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, t, s), expected, atol=2 / 255)
    assert fig.artists["colorbar"].mappable is image
    assert fig.ax.get_xlabel() == "time t" and fig.ax.get_ylabel() == "state s"
    assert fig.ax.get_title() == "V"
    assert image.get_clim() == (0.0, 11.0)


def test_heatmap_update_rescales_and_reshapes():
    fig = plots.heatmap(np.zeros((3, 4)), xlabel="t", ylabel="s")
    new = np.arange(10, dtype=float).reshape(5, 2) - 3.0
    fig.update(new)
    image = fig.artists["image"]
    assert image.get_array().shape == (2, 5)
    np.testing.assert_array_equal(image.get_array(), new.T)
    assert image.get_clim() == (-3.0, 6.0)
    xs, ys = mesh_edges(image)
    np.testing.assert_array_equal(xs, np.arange(-0.5, 5.0))
    np.testing.assert_array_equal(ys, [-0.5, 0.5, 1.5])
    assert fig.ax.get_xlim() == (-0.5, 4.5) and fig.ax.get_ylim() == (-0.5, 1.5)
    for t, s in [(0, 0), (4, 0), (0, 1), (3, 1)]:
        expected = np.array(image.cmap(image.norm(new[t, s])))
        np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, t, s), expected, atol=2 / 255)


def test_heatmap_nan_cells_are_blank():
    array = np.arange(6, dtype=float).reshape(3, 2)
    array[1, 0] = np.nan
    fig = plots.heatmap(array, xlabel="t", ylabel="s")
    image = fig.artists["image"]
    assert image.get_clim() == (0.0, 5.0)
    np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, 1, 0), [1.0, 1.0, 1.0, 1.0])  # the white background
    np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, 1, 1), image.cmap(image.norm(3.0)), atol=2 / 255)
    fig.update(np.where(np.isnan(array), 0.0, np.nan))  # same shape: only the former nan is colored
    assert fig.artists["image"] is image
    np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, 1, 0), image.cmap(image.norm(0.0)), atol=2 / 255)
    np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, 1, 1), [1.0, 1.0, 1.0, 1.0])


def test_heatmap_reshaping_update_replaces_the_mesh_and_the_colorbar_follows():
    fig = plots.heatmap(np.arange(12, dtype=float).reshape(3, 4), xlabel="t", ylabel="s", cmap="magma")
    old, colorbar = fig.artists["image"], fig.artists["colorbar"]
    fig.update(np.ones((3, 4)) * np.arange(4.0))  # same shape: the same mesh
    assert fig.artists["image"] is old

    new_array = np.arange(10, dtype=float).reshape(5, 2) + 20.0
    fig.update(new_array)
    mesh = fig.artists["image"]
    assert mesh is not old and old.axes is None and old not in fig.ax.collections
    assert [c for c in fig.ax.collections if isinstance(c, QuadMesh)] == [mesh]
    assert mesh.get_zorder() == 0 and mesh.cmap.name == "magma"
    np.testing.assert_array_equal(mesh.get_array(), new_array.T)
    assert fig.artists["colorbar"] is colorbar and colorbar.mappable is mesh and mesh.colorbar is colorbar
    assert mesh.get_clim() == (20.0, 29.0)
    fig.fig.canvas.draw()
    assert colorbar.ax.get_ylim() == (20.0, 29.0)
    mesh.set_clim(0.0, 50.0)  # as a notebook does after update: the colorbar follows the new mesh
    fig.fig.canvas.draw()
    assert colorbar.ax.get_ylim() == (0.0, 50.0)
    fig.update(new_array - 5.0)
    fig.fig.canvas.draw()
    assert fig.artists["image"] is mesh and colorbar.ax.get_ylim() == (15.0, 24.0)


def test_heatmap_discrete_policy_has_one_color_per_action():
    policy = np.array([[0, 1, 2], [2, 2, 0], [1, 0, 3]])
    fig = plots.heatmap(policy, xlabel="t", ylabel="s", discrete=True)
    fig.fig.canvas.draw()
    image = fig.artists["image"]
    np.testing.assert_array_equal(image.get_array(), policy.T)
    colors = np.array([image.cmap(image.norm(k)) for k in range(4)])
    assert len({tuple(c) for c in colors}) == 4  # 4 actions, 4 colors
    np.testing.assert_array_equal(fig.artists["colorbar"].get_ticks(), [0, 1, 2, 3])
    for t, s in [(0, 0), (2, 2), (1, 0)]:
        np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, t, s), colors[policy[t, s]], atol=2 / 255)
    reshaped = np.array([[1, 2], [2, 1], [1, 1]])  # (3, 3) -> (3, 2): a new mesh
    fig.update(reshaped)
    image = fig.artists["image"]
    assert fig.artists["colorbar"].mappable is image
    np.testing.assert_array_equal(image.get_array(), reshaped.T)
    np.testing.assert_array_equal(fig.artists["colorbar"].get_ticks(), [1, 2])
    assert image.cmap(image.norm(1)) != image.cmap(image.norm(2))
    for t, s in [(0, 0), (0, 1), (1, 0), (2, 1)]:
        np.testing.assert_allclose(pixel_rgba(fig.fig, fig.ax, t, s), image.cmap(image.norm(reshaped[t, s])), atol=2 / 255)


def test_heatmap_rejects_bad_inputs():
    with pytest.raises(ValueError, match="2-d"):
        plots.heatmap(np.zeros(5), xlabel="t", ylabel="s")
    with pytest.raises(ValueError, match="integers"):
        plots.heatmap(np.full((2, 2), 0.5), xlabel="t", ylabel="s", discrete=True)
    with pytest.raises(ValueError, match="non-finite"):
        plots.heatmap(np.array([[0.0, np.inf]]), xlabel="t", ylabel="s")
    fig = plots.heatmap(np.zeros((2, 2)), xlabel="t", ylabel="s")
    with pytest.raises(ValueError, match="2-d"):
        fig.update(np.zeros((2, 2, 2)))


# --------------------------------------------------------------------------- curves


def test_curves_lines_and_band_vertices():
    x = np.array([1.0, 2.0, 3.0])
    means = np.array([[0.0, 1.0, 2.0], [5.0, 4.0, 3.0]])
    lower, upper = means - 0.5, means + np.array([0.1, 0.2, 0.3])
    fig = plots.curves(x, means, lower, upper, labels=["a", "b"], xlabel="episode", ylabel="return")
    fig.fig.canvas.draw()
    for line, y in zip(fig.artists["lines"], means):
        np.testing.assert_array_equal(line.get_xdata(), x)
        np.testing.assert_array_equal(line.get_ydata(), y)
    polygons = [p.vertices for p in fig.artists["bands"].get_paths()]
    assert len(polygons) == 2
    # lower edge left to right, then upper edge right to left (then the closing vertex)
    expected0 = [(1, -0.5), (2, 0.5), (3, 1.5), (3, 2.3), (2, 1.2), (1, 0.1)]
    np.testing.assert_allclose(polygons[0][:6], expected0)
    np.testing.assert_allclose(polygons[0][6], expected0[0])
    assert [t.get_text() for t in fig.artists["legend"].get_texts()] == ["a", "b"]
    lo, hi = fig.ax.get_ylim()
    assert lo < -0.5 and hi > 5.1


def test_curves_update_replaces_data_and_bands():
    x = np.arange(1.0, 5.0)
    fig = plots.curves(x, np.zeros(4))
    assert len(fig.artists["bands"].get_paths()) == 0
    means = np.array([1.0, 2.0, 3.0, 4.0])
    fig.update(means, means - 1, means + 1)
    np.testing.assert_array_equal(fig.artists["lines"][0].get_ydata(), means)
    verts = fig.artists["bands"].get_paths()[0].vertices[:8]
    np.testing.assert_allclose(verts[:, 1], np.concatenate([means - 1, (means + 1)[::-1]]))
    fig.update(2 * means)  # no band given: the old band must not stay on screen
    assert len(fig.artists["bands"].get_paths()) == 0
    assert fig.ax.get_ylim()[1] > 8.0
    fig.update(np.ones(2), x=np.array([10.0, 20.0]))
    np.testing.assert_array_equal(fig.artists["lines"][0].get_xdata(), [10.0, 20.0])
    fig.fig.canvas.draw()


def test_curves_logx():
    x = np.logspace(0, 3, 20)
    fig = plots.curves(x, np.log(x)[None, :], logx=True)
    assert fig.ax.get_xscale() == "log"
    fig.fig.canvas.draw()
    with pytest.raises(ValueError, match="positive"):
        plots.curves(np.array([0.0, 1.0]), np.zeros(2), logx=True)


def test_curves_rejects_bad_inputs():
    x = np.arange(3.0)
    with pytest.raises(ValueError, match=r"shape \(k, 3\)"):
        plots.curves(x, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="together"):
        plots.curves(x, np.zeros(3), lower=np.zeros(3))
    with pytest.raises(ValueError, match="lower has shape"):
        plots.curves(x, np.zeros((2, 3)), np.zeros((1, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="lower exceeds upper"):
        plots.curves(x, np.zeros(3), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="labels"):
        plots.curves(x, np.zeros((2, 3)), labels=["only one"])
    fig = plots.curves(x, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="made with 2"):
        fig.update(np.zeros((3, 3)))


# --------------------------------------------------------------------------- confidence_band


def test_confidence_band_matches_a_direct_computation():
    rng = np.random.default_rng(11)
    samples = rng.normal(size=(30, 2, 3))
    mean, lower, upper = plots.confidence_band(samples, level=0.9)
    z = statistics.NormalDist().inv_cdf(0.95)
    for i in range(2):
        for j in range(3):
            column = list(samples[:, i, j])
            m = statistics.fmean(column)
            half = z * statistics.stdev(column) / math.sqrt(30)
            assert mean[i, j] == pytest.approx(m, abs=1e-12)
            assert lower[i, j] == pytest.approx(m - half, abs=1e-12)
            assert upper[i, j] == pytest.approx(m + half, abs=1e-12)
    m1, _, _ = plots.confidence_band(samples, axis=1)
    assert m1.shape == (30, 3)


@pytest.mark.parametrize("level", [0.5, 0.9, 0.95, 0.99, 0.999])
def test_confidence_band_uses_the_normal_quantile(level):
    # two samples {-1, 1}: mean 0, s = sqrt(2), half-width z * sqrt(2) / sqrt(2) = z,
    # and z must solve Phi(z) = (1 + level) / 2 with Phi(z) = (1 + erf(z / sqrt 2)) / 2
    _, _, upper = plots.confidence_band(np.array([-1.0, 1.0]), level=level)
    z = float(upper)
    assert 0.5 * (1 + math.erf(z / math.sqrt(2))) == pytest.approx(0.5 + level / 2, abs=1e-12)


def test_confidence_band_coverage_by_monte_carlo():
    # 4000 independent experiments of n = 200 uniform samples (true mean 1/2);
    # the coverage must be 0.95 up to 4 standard errors sqrt(0.95 * 0.05 / 4000) (+ 0.005 CLT bias)
    rng = np.random.default_rng(2024)
    reps, n = 4000, 200
    samples = rng.random((n, reps))
    _, lower, upper = plots.confidence_band(samples, level=0.95)
    coverage = np.mean((lower <= 0.5) & (0.5 <= upper))
    assert abs(coverage - 0.95) <= 4 * math.sqrt(0.95 * 0.05 / reps) + 0.005


@pytest.mark.parametrize(
    "samples, kwargs, message",
    [
        (np.zeros(5), dict(level=1.0), "level"),
        (np.zeros(5), dict(level=0.0), "level"),
        (np.zeros(1), {}, "at least 2"),
        (np.zeros((3, 2)), dict(axis=2), "axis"),
        (np.array([0.0, np.nan]), {}, "non-finite"),
    ],
)
def test_confidence_band_rejects_bad_inputs(samples, kwargs, message):
    with pytest.raises(ValueError, match=message):
        plots.confidence_band(samples, **kwargs)
