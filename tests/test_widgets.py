"""Tests of course.widgets: sliders, and a figure driven headless by its sliders."""

import matplotlib

matplotlib.use("Agg")

import ipywidgets  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from course import plots, widgets  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


class TwoPointLaw:
    """The law (1 - p) delta_0 + p delta_1, with its functionals in closed form:
    mean p; the tau-quantile is 0 when tau <= 1 - p and 1 otherwise; the worst
    alpha-fraction is all at 0 when alpha <= 1 - p, so cvar = max(0, alpha - (1 - p)) / alpha."""

    def __init__(self, p):
        self.p = p
        self.atoms = np.array([0.0, 1.0])
        self.probs = np.array([1.0 - p, p])

    def mean(self):
        return self.p

    def quantile(self, tau):
        return 0.0 if tau <= 1.0 - self.p else 1.0

    def cvar(self, alpha):
        return max(0.0, alpha - (1.0 - self.p)) / alpha


class UniformLaw:
    """Uniform law on {0, ..., k - 1}, functionals computed directly from the definitions."""

    def __init__(self, k):
        self.atoms = np.arange(float(k))
        self.probs = np.full(k, 1.0 / k)

    def mean(self):
        return float(self.atoms.mean())

    def quantile(self, tau):
        return float(np.ceil(tau * len(self.atoms) - 1e-12) - 1)

    def cvar(self, alpha):
        cdf = np.cumsum(self.probs)
        pieces = np.minimum(cdf, alpha) - np.minimum(cdf - self.probs, alpha)
        return float(self.atoms @ pieces / alpha)


def heights(fig):
    return np.array([path.vertices[:4, 1].max() for path in fig.artists["bars"].get_paths()])


def make_ui(**kwargs):
    calls = []

    def compute(p, alpha):
        calls.append((p, alpha))
        return {"law": TwoPointLaw(p), "alpha": alpha, "_text": f"P(W = 1) = {p:.2f}"}

    fig = plots.return_law(TwoPointLaw(0.2), alpha=0.5)
    sliders = {
        "p": widgets.slider("p", 0.2, 0.0, 1.0, 0.05),
        "alpha": widgets.slider("alpha", 0.5, 0.05, 1.0, 0.05, description="risk level"),
    }
    return widgets.interactive_figure(fig, compute, sliders, **kwargs), fig, calls


# --------------------------------------------------------------------------- slider


def test_slider_float_and_int():
    s = widgets.slider("p", 0.1, 0.0, 0.5, 0.01)
    assert isinstance(s, ipywidgets.FloatSlider)
    assert (s.value, s.min, s.max, s.step) == (0.1, 0.0, 0.5, 0.01)
    assert s.description == "p" and s.continuous_update is True
    assert s.readout_format == ".2f"
    k = widgets.slider("H", 20, 1, 50, 1, kind="int", description="horizon", continuous_update=False)
    assert isinstance(k, ipywidgets.IntSlider)
    assert (k.value, k.min, k.max, k.step) == (20, 1, 50, 1)
    assert k.description == "horizon" and k.continuous_update is False
    assert widgets.slider("c", 0.25, 0.0, 1.0, 0.25).readout_format == ".2f"
    assert widgets.slider("c", 2.0, 0.0, 10.0, 1.0).readout_format == ".0f"


@pytest.mark.parametrize(
    "args, kwargs, message",
    [
        ((0.1, 0.0, 0.5, 0.01), dict(kind="double"), "kind"),
        ((0.6, 0.0, 0.5, 0.01), {}, "outside"),
        ((0.1, 0.5, 0.0, 0.01), {}, "exceeds"),
        ((0.1, 0.0, 0.5, 0.0), {}, "step"),
        ((0.1, 0.0, float("nan"), 0.01), {}, "finite"),
        ((1.5, 0, 5, 1), dict(kind="int"), "integer"),
        (("a", 0, 5, 1), {}, "number"),
    ],
)
def test_slider_rejects_bad_inputs(args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        widgets.slider("x", *args, **kwargs)


# --------------------------------------------------------------------------- interactive_figure


def test_interactive_draws_once_at_start():
    ui, fig, calls = make_ui()
    assert calls == [(0.2, 0.5)]
    assert ui.text == "P(W = 1) = 0.20" and "P(W = 1) = 0.20" in ui.label.value
    assert isinstance(ui.view, ipywidgets.Image)
    assert bytes(ui.view.value).startswith(PNG_SIGNATURE)
    assert isinstance(ui.widget, ipywidgets.VBox)
    children = ui.widget.children
    assert children[:2] == (ui.sliders["p"], ui.sliders["alpha"])
    assert ui.label in children and ui.view in children and ui.output in children
    assert isinstance(ui.output, ipywidgets.Output)
    assert len(ui.timings) == 1 and ui.timings[0] > 0


def test_setting_a_slider_value_triggers_compute_and_changes_the_artists():
    ui, fig, calls = make_ui()
    before_png = ui.view.value
    np.testing.assert_allclose(heights(fig), [0.8, 0.2])
    ui.sliders["p"].value = 0.7  # what a user's drag does
    assert calls[-1] == (0.7, 0.5)
    np.testing.assert_allclose(heights(fig), [0.3, 0.7])
    # alpha = 0.5 <= 1 - p = 0.3 is false: VaR = 1, CVaR = (0.5 - 0.3) / 0.5 = 0.4, mean = 0.7
    assert fig.artists["var"].get_xdata()[0] == 1.0
    assert fig.artists["cvar"].get_xdata()[0] == pytest.approx(0.4)
    assert fig.artists["mean"].get_xdata()[0] == pytest.approx(0.7)
    assert ui.text == "P(W = 1) = 0.70" and "P(W = 1) = 0.70" in ui.label.value
    assert bytes(ui.view.value) != bytes(before_png) and bytes(ui.view.value).startswith(PNG_SIGNATURE)
    ui.sliders["alpha"].value = 0.1
    assert calls[-1] == (0.7, 0.1)
    assert fig.alpha == 0.1
    assert fig.artists["var"].get_xdata()[0] == 0.0  # 0.1 <= 0.3: the worst 10 % are all at 0
    assert fig.artists["cvar"].get_xdata()[0] == 0.0


def test_callback_is_the_slider_observer():
    ui, fig, calls = make_ui()
    n = len(calls)
    ui.callback({"name": "value", "old": 0.2, "new": 0.2, "owner": ui.sliders["p"], "type": "change"})
    assert len(calls) == n + 1
    ui.sliders["p"].unobserve(ui.callback, names="value")
    ui.sliders["p"].value = 0.9
    assert len(calls) == n + 1  # detached: nothing happens


def test_update_applies_several_values_with_one_compute():
    ui, fig, calls = make_ui()
    n = len(calls)
    elapsed = ui.update(p=0.4, alpha=0.25)
    assert len(calls) == n + 1 and calls[-1] == (0.4, 0.25)
    assert isinstance(elapsed, float) and elapsed > 0
    assert elapsed == ui.timings[-1]
    assert (ui.sliders["p"].value, ui.sliders["alpha"].value) == (0.4, 0.25)
    np.testing.assert_allclose(heights(fig), [0.6, 0.4])
    assert ui.values() == {"p": 0.4, "alpha": 0.25}


def test_update_rejects_unknown_names_and_out_of_range_values():
    ui, fig, calls = make_ui()
    with pytest.raises(ValueError, match="unknown slider name"):
        ui.update(q=0.3)
    with pytest.raises(ValueError, match=r"'p': value 1.5 is outside"):
        ui.update(p=1.5)
    assert ui.sliders["p"].value == 0.2  # unchanged, not silently clamped


def test_number_of_atoms_driven_by_an_int_slider():
    fig = plots.return_law(UniformLaw(3))
    ui = widgets.interactive_figure(
        fig, lambda k: {"law": UniformLaw(k)}, {"k": widgets.slider("k", 3, 1, 200, 1, kind="int")}
    )
    assert len(fig.artists["bars"].get_paths()) == 3
    ui.sliders["k"].value = 200
    assert len(fig.artists["bars"].get_paths()) == 200
    np.testing.assert_allclose(heights(fig), 1 / 200)
    # uniform on {0..199}, alpha = 0.1: the worst 20 atoms, VaR = 19, CVaR = mean of 0..19 = 9.5
    assert fig.artists["var"].get_xdata()[0] == 19.0
    assert fig.artists["cvar"].get_xdata()[0] == pytest.approx(9.5)
    ui.update(k=1)
    assert len(fig.artists["bars"].get_paths()) == 1
    with pytest.raises(ValueError, match="integers"):
        ui.update(k=2.5)


def test_grid_world_driven_by_a_slider():
    fig = plots.grid_world((2, 3), pit=[(1, 2)], exit=(1, 3), start=(1, 1))

    def compute(scale):
        return {"values": scale * np.arange(6.0).reshape(2, 3), "policy": np.full((2, 3), 2)}

    ui = widgets.interactive_figure(fig, compute, {"scale": widgets.slider("scale", 1.0, 0.5, 2.0, 0.5)})
    ui.sliders["scale"].value = 2.0
    np.testing.assert_array_equal(fig.artists["values"].get_array(), 2.0 * np.arange(6.0).reshape(2, 3))
    assert ui.text == "" and ui.label.value == ""  # compute gave no text


def test_continuous_update_override():
    ui, _, _ = make_ui(continuous_update=False)
    assert all(s.continuous_update is False for s in ui.sliders.values())
    ui2, _, _ = make_ui()
    assert all(s.continuous_update is True for s in ui2.sliders.values())


def test_bad_compute_results_raise_value_error():
    fig = plots.return_law(TwoPointLaw(0.5))
    p = {"p": widgets.slider("p", 0.5, 0.0, 1.0, 0.1)}
    with pytest.raises(ValueError, match="must return a dict"):
        widgets.interactive_figure(fig, lambda p: TwoPointLaw(p), p)
    with pytest.raises(ValueError, match="does not accept"):
        widgets.interactive_figure(fig, lambda p: {"law": TwoPointLaw(p), "beta": 1.0}, dict(p=widgets.slider("p", 0.5, 0, 1, 0.1)))
    with pytest.raises(ValueError, match="alpha"):  # the figure's own validation reaches the caller
        widgets.interactive_figure(fig, lambda p: {"law": TwoPointLaw(p), "alpha": 0.0}, dict(p=widgets.slider("p", 0.5, 0, 1, 0.1)))


def test_bad_construction_arguments():
    fig = plots.return_law(TwoPointLaw(0.5))
    good = {"p": widgets.slider("p", 0.5, 0.0, 1.0, 0.1)}
    with pytest.raises(ValueError, match="updatable figure"):
        widgets.interactive_figure(object(), lambda p: {}, good)
    with pytest.raises(ValueError, match="callable"):
        widgets.interactive_figure(fig, 3, good)
    with pytest.raises(ValueError, match="widget"):
        widgets.interactive_figure(fig, lambda p: {}, {"p": 0.5})
    with pytest.raises(ValueError, match="keyword names"):
        widgets.interactive_figure(fig, lambda p: {}, {"not a name": widgets.slider("p", 0.5, 0, 1, 0.1)})


class FakeLiveCanvas(ipywidgets.DOMWidget):
    """Stands for an ipympl canvas: a widget that redraws on draw_idle()."""

    def __init__(self):
        super().__init__()
        self.idle_draws = 0

    def draw_idle(self):
        self.idle_draws += 1


class FakeFigure:
    def __init__(self):
        self.fig = type("Fig", (), {"canvas": FakeLiveCanvas()})()
        self.received = []

    def update(self, x):
        self.received.append(x)


def test_live_canvas_is_shown_as_is_and_redrawn_idle():
    fake = FakeFigure()
    ui = widgets.interactive_figure(fake, lambda x: {"x": 2 * x}, {"x": widgets.slider("x", 1, 0, 5, 1, kind="int")})
    assert ui.view is fake.fig.canvas and ui.view in ui.widget.children
    assert fake.received == [2] and fake.fig.canvas.idle_draws == 1
    ui.sliders["x"].value = 3
    assert fake.received == [2, 6] and fake.fig.canvas.idle_draws == 2


def png_size(png: bytes) -> tuple[int, int]:
    """Width and height of a PNG, read from its IHDR chunk."""
    assert png.startswith(PNG_SIGNATURE)
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def test_image_is_drawn_for_high_density_screens_and_shown_at_the_figure_size():
    ui, fig, _ = make_ui()
    fig.fig.set_size_inches(6.0, 3.0)
    fig.fig.set_dpi(100)
    ui.update(p=0.3)
    assert ui.css_size == (600, 300)
    assert png_size(bytes(ui.view.value)) == (600 * widgets.PIXEL_RATIO, 300 * widgets.PIXEL_RATIO)
    # never wider than the figure's own size (the box would stretch an image of width auto)
    assert ui.view.layout.width == "600px" and ui.view.layout.max_width == "100%"
    assert ui.view.layout.height == "auto"
    assert (ui.view.width, ui.view.height) == ("600", "300")
    assert ui.label.layout.max_width == "600px"                          # the text wraps at the figure's width
    fig.fig.set_size_inches(3.0, 2.0)
    ui.update(p=0.4)                                                     # a narrow figure: the sliders' width
    assert png_size(ui.png) == (600, 400) and ui.view.layout.width == "300px"
    assert ui.label.layout.max_width == widgets.SLIDER_WIDTH


def test_status_text_wraps_and_is_escaped():
    fig = plots.return_law(TwoPointLaw(0.5))
    ui = widgets.interactive_figure(fig, lambda p: {"law": TwoPointLaw(p), "_text": f"a < b & p = {p}"},
                                    {"p": widgets.slider("p", 0.5, 0.0, 1.0, 0.1)})
    assert isinstance(ui.label, ipywidgets.HTML)
    assert "white-space: normal" in ui.label.value and "a &lt; b &amp; p = 0.5" in ui.label.value
    assert ui.text == "a < b & p = 0.5"


def test_sliders_share_one_description_width():
    a = widgets.slider("p", 0.1, 0.0, 0.5, 0.01)
    b = widgets.slider("H", 20, 1, 50, 1, kind="int", description="a much longer description")
    assert a.style.description_width == b.style.description_width == widgets.DESCRIPTION_WIDTH
    assert a.layout.width == b.layout.width == widgets.SLIDER_WIDTH


def test_displayed_panel_carries_a_static_png_of_its_figure():
    ui, _, _ = make_ui()
    ui.sliders["p"].value = 0.6
    data, metadata = ui.widget._repr_mimebundle_()
    assert data["application/vnd.jupyter.widget-view+json"]["model_id"] == ui.widget.model_id
    import base64

    assert base64.b64decode(data["image/png"]) == bytes(ui.view.value)   # the last figure drawn
    assert metadata["image/png"] == {"width": ui.css_size[0], "height": ui.css_size[1]}
    assert ui._repr_mimebundle_() == (data, metadata)


def pixels(png: bytes) -> np.ndarray:
    """The RGBA pixels of a PNG (decoded by Pillow, an independent reader)."""
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def savefig_pixels(fig) -> np.ndarray:
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=widgets.PIXEL_RATIO * fig.dpi)
    return pixels(buffer.getvalue())


def test_redrawn_image_has_the_pixels_savefig_draws():
    """The panel's own Agg canvas and PNG writer give exactly savefig's pixels, move after move."""
    x = np.arange(50.0)
    fig = plots.curves(x, np.stack([np.sin(x / 7), np.cos(x / 5)]), np.stack([np.sin(x / 7) - 0.2] * 2),
                       np.stack([np.sin(x / 7) + 0.2] * 2), labels=["a", "b"], xlabel="step", ylabel="value")
    ui = widgets.interactive_figure(
        fig, lambda k: {"means": np.stack([np.sin(x / k), np.cos(x / k)]), "_text": f"k = {k}"},
        {"k": widgets.slider("k", 7, 2, 12, 1, kind="int")})
    canvas, dpi = fig.fig.canvas, fig.fig.dpi
    for k in (3, 9, 12):
        ui.sliders["k"].value = k
        assert np.array_equal(pixels(ui.png), savefig_pixels(fig.fig))
    assert fig.fig.canvas is canvas and fig.fig.dpi == dpi      # the figure keeps its canvas and dpi
    law_ui, law_fig, _ = make_ui()
    law_ui.update(p=0.35, alpha=0.2)
    assert np.array_equal(pixels(law_ui.png), savefig_pixels(law_fig.fig))


def test_transparent_figure_keeps_its_alpha_channel():
    ui, fig, _ = make_ui()
    fig.fig.patch.set_alpha(0.0)
    fig.ax.patch.set_alpha(0.5)
    ui.update(p=0.7)
    assert ui.png[25] == 6                                         # colour type RGBA, not RGB
    assert np.array_equal(pixels(ui.png), savefig_pixels(fig.fig))
    assert pixels(ui.png)[0, 0, 3] == 0


def test_png_from_rgba_round_trips_and_checks_its_input():
    rng = np.random.default_rng(1)
    opaque = rng.integers(0, 256, size=(7, 5, 4), dtype=np.uint8)
    opaque[:, :, 3] = 255
    assert widgets.png_from_rgba(opaque)[25] == 2                 # colour type RGB
    np.testing.assert_array_equal(pixels(widgets.png_from_rgba(opaque)), opaque)
    seen_through = rng.integers(0, 256, size=(3, 4, 4), dtype=np.uint8)
    np.testing.assert_array_equal(pixels(widgets.png_from_rgba(seen_through, level=9)), seen_through)
    assert png_size(widgets.png_from_rgba(opaque)) == (5, 7)
    for bad in (opaque.astype(np.float64), opaque[:, :, :3], np.zeros((0, 3, 4), dtype=np.uint8)):
        with pytest.raises(ValueError, match="rgba must be"):
            widgets.png_from_rgba(bad)
