"""Tests of course.render: a canvas that reuses glyph images draws exactly what an uncached canvas draws."""

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402

from course.render import PanelCanvas, TextCachingRenderer  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def plain_pixels(fig) -> np.ndarray:
    """The figure drawn by a fresh, uncached Agg canvas (what savefig draws)."""
    own = fig.canvas
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    pixels = np.asarray(canvas.buffer_rgba()).copy()
    fig.set_canvas(own)
    return pixels


def cached_pixels(fig, canvas: PanelCanvas) -> np.ndarray:
    own = fig.canvas
    fig.set_canvas(canvas)
    canvas.draw()
    pixels = np.asarray(canvas.buffer_rgba()).copy()
    fig.set_canvas(own)
    return pixels


def assert_same_as_plain(fig, canvas):
    got, expected = cached_pixels(fig, canvas), plain_pixels(fig)
    assert got.shape == expected.shape
    differ = np.argwhere(np.any(got != expected, axis=-1))
    assert differ.size == 0, f"{len(differ)} pixels differ from an uncached draw, first at {differ[:3].tolist()}"


def text_figure():
    fig, ax = plt.subplots(figsize=(4.0, 3.0), dpi=80)
    x = np.linspace(0.0, 1.0, 30)
    ax.plot(x, x ** 2, label=r"$\alpha = 0.1$")
    ax.plot(x, np.sqrt(x), label="CVaR, quantile")
    ax.legend(loc="upper left")
    ax.set_title("Law of the return $W$")
    ax.set_xlabel(r"$\frac{1}{2}$ of the budget")           # a fraction: mathtext with a rule
    ax.set_ylabel("probability", rotation=90)
    notes = {
        "plain": ax.text(0.1, 0.8, "VaR ≤ CVaR", fontsize=9),
        "rotated": ax.text(0.7, 0.2, "tilted", rotation=33.0),
        "crisp": ax.text(0.3, 0.5, "no antialiasing", antialiased=False),
        "clipped": ax.text(0.95, 0.5, "cut at the frame", clip_on=True),
    }
    fig.text(0.01, 0.01, "figure text", color="tab:red", alpha=0.6)
    return fig, ax, notes


def test_a_redrawn_figure_reuses_its_glyphs_and_keeps_its_pixels():
    fig, ax, notes = text_figure()
    canvas = PanelCanvas(fig)
    assert_same_as_plain(fig, canvas)
    renderer = canvas.get_renderer()
    assert isinstance(renderer, TextCachingRenderer)
    first_misses = renderer.misses
    assert renderer.hits == 0 and first_misses > 10
    assert_same_as_plain(fig, canvas)
    # the second draw rasterizes only the fraction (mathtext with a rule is never cached)
    assert renderer.misses - first_misses == 1
    assert renderer.hits >= first_misses - 1


@pytest.mark.parametrize("change", [
    lambda ax, n: n["plain"].set_text("VaR ≥ EVaR"),
    lambda ax, n: n["plain"].set_color("tab:green"),            # same glyphs, another colour: a hit
    lambda ax, n: n["plain"].set_alpha(0.3),
    lambda ax, n: n["plain"].set_fontsize(13),
    lambda ax, n: n["plain"].set_fontweight("bold"),
    lambda ax, n: n["plain"].set_fontstyle("italic"),
    lambda ax, n: n["plain"].set_family("serif"),
    lambda ax, n: n["plain"].set_position((0.1004, 0.8)),       # a fraction of a pixel to the right
    lambda ax, n: n["rotated"].set_rotation(34.0),
    lambda ax, n: n["crisp"].set_antialiased(True),
    lambda ax, n: ax.set_xlim(-0.3, 0.9),                         # every tick label moves
    lambda ax, n: ax.set_title("Law of the return $W_2$"),
    lambda ax, n: ax.figure.set_dpi(97),                         # another canvas size: a new renderer
])
def test_every_kind_of_change_is_drawn_as_an_uncached_canvas_draws_it(change):
    fig, ax, notes = text_figure()
    canvas = PanelCanvas(fig)
    assert_same_as_plain(fig, canvas)
    change(ax, notes)
    assert_same_as_plain(fig, canvas)
    assert_same_as_plain(fig, canvas)


def test_a_colour_change_reuses_the_glyphs():
    fig, ax, notes = text_figure()
    canvas = PanelCanvas(fig)
    cached_pixels(fig, canvas)
    renderer = canvas.get_renderer()
    misses = renderer.misses
    notes["plain"].set_color("tab:purple")
    assert_same_as_plain(fig, canvas)
    assert renderer.misses - misses == 1                        # the fraction only


def test_text_rcparams_are_part_of_the_key():
    fig, ax, notes = text_figure()
    canvas = PanelCanvas(fig)
    assert_same_as_plain(fig, canvas)
    for hinting in ("none", "native", "auto"):
        with matplotlib.rc_context({"text.hinting": hinting, "mathtext.fontset": "stix"}):
            assert_same_as_plain(fig, canvas)
    assert_same_as_plain(fig, canvas)


def test_the_cache_is_bounded_and_can_be_off():
    fig, ax, notes = text_figure()
    for max_texts in (0, 3):
        renderer = TextCachingRenderer(320, 240, 80, max_texts=max_texts)
        for position in np.linspace(0.1, 0.9, 12):
            notes["plain"].set_x(position)
            fig.draw(renderer)
            assert len(renderer._texts) <= max_texts
        assert renderer.hits == 0 or max_texts > 0
    with pytest.raises(ValueError, match="max_texts"):
        TextCachingRenderer(10, 10, 72, max_texts=-1)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(
    st.text(alphabet="abcxyz0123456789 .,-+=αβτ≤", min_size=0, max_size=12),
    st.floats(0.0, 1.0), st.floats(0.0, 1.0),
    st.sampled_from([0.0, 15.0, 90.0, 271.5]),
    st.sampled_from([6.0, 9.5, 14.0]),
    st.sampled_from(["black", "tab:blue", (1.0, 0.0, 0.0, 0.4)]),
    st.booleans()), min_size=1, max_size=6))
def test_random_edits_of_a_text_keep_uncached_pixels(edits):
    fig, ax = plt.subplots(figsize=(2.0, 1.5), dpi=60)
    ax.plot([0, 1], [0, 1])
    label = ax.text(0.5, 0.5, "start")
    canvas = PanelCanvas(fig)
    assert_same_as_plain(fig, canvas)
    for text, x, y, angle, size, color, antialiased in edits:
        label.set(text=text, x=x, y=y, rotation=angle, fontsize=size, color=color, antialiased=antialiased)
        assert_same_as_plain(fig, canvas)
