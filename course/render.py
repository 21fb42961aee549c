"""Savefig's pixels of a figure, redrawn fast: the canvas and the PNG writer of a panel.

A panel of :mod:`course.widgets` redraws its figure after every slider move.  Two things
dominate such a redraw, and this module makes both cheaper without changing one pixel:

- **Text.**  Matplotlib's Agg renderer lays out every string and rasterizes each of its
  glyphs anew at every draw (about 0.2 ms per glyph), although most texts of a panel (tick
  labels of fixed axes, titles, legends) are the same from one move to the next.
  :class:`TextCachingRenderer` keeps the glyph images that one ``draw_text`` call
  blended into the canvas, keyed by everything that determines them (the string, the
  resolved font and size, the position, the angle, antialiasing, the text rcParams); the
  next call with the same key blends the same images at the same places with the current
  graphics context (colour, alpha, clipping).  The canvas receives exactly the same
  operations, so its pixels are those of an uncached draw.
- **PNG.**  :func:`png_from_rgba` writes the rows unfiltered at zlib level 1, about three
  times faster than Pillow's adaptive filters for the same size on figures (mostly flat
  colours).

:class:`PanelCanvas` is a ``FigureCanvasAgg`` whose renderer is a
:class:`TextCachingRenderer`.
"""

from __future__ import annotations

import struct
import zlib
from collections import OrderedDict

import matplotlib as mpl
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg
from matplotlib.font_manager import findfont

__all__ = ["png_from_rgba", "TextCachingRenderer", "PanelCanvas"]

#: rcParams that change how a string is rasterized, read into every key of the text cache.
TEXT_RCPARAMS = ("text.hinting", "text.kerning_factor", "text.antialiased",
                 "mathtext.fontset", "mathtext.default", "mathtext.fallback")


def _text_rc() -> tuple:
    """The current values of :data:`TEXT_RCPARAMS`, hashable."""
    return tuple(repr(mpl.rcParams[name]) for name in TEXT_RCPARAMS if name in mpl.rcParams)


def png_from_rgba(rgba: np.ndarray, level: int = 1) -> bytes:
    """A PNG image of an (h, w, 4) uint8 array of RGBA pixels, written directly with zlib.

    The image is stored as RGB when every pixel is opaque (as for a figure with an opaque
    background) and as RGBA otherwise; either way it decodes to exactly these pixels.  Rows are
    stored unfiltered and compressed at ``level`` (1: fast): for figures, mostly flat colours,
    the file is about as small as with Pillow's adaptive filters and is written about three
    times faster.

    Parameters
    ----------
    rgba : ndarray of uint8, shape (h, w, 4)
    level : int, default 1
        zlib compression level, 0 to 9.

    Returns
    -------
    bytes
    """
    rgba = np.asarray(rgba)
    if rgba.dtype != np.uint8 or rgba.ndim != 3 or rgba.shape[2] != 4 or 0 in rgba.shape[:2]:
        raise ValueError(f"rgba must be a non-empty (h, w, 4) array of uint8, got {rgba.dtype} {rgba.shape}")
    height, width = rgba.shape[:2]
    opaque = bool(rgba[:, :, 3].min() == 255)
    channels = 3 if opaque else 4
    rows = np.empty((height, 1 + width * channels), dtype=np.uint8)
    rows[:, 0] = 0                                       # each row's filter byte: none
    body = rows[:, 1:]
    for channel in range(channels):                      # one plane at a time: a fast strided copy
        body[:, channel::channels] = rgba[:, :, channel]

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2 if opaque else 6, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(rows.data, level)) + chunk(b"IEND", b""))


class _GlyphRecorder:
    """Stands for the Agg core during one ``draw_text``: passes each glyph image on and keeps a copy.

    Any other use of the core (the rules of a fraction in mathtext, say) makes the recording
    incomplete, and such a text is not cached.
    """

    def __init__(self, core, gc):
        self.core, self.gc = core, gc
        self.glyphs: list[tuple[np.ndarray, int, int, float]] = []
        self.complete = True

    def draw_text_image(self, image, x, y, angle, gc):
        try:
            self.glyphs.append((np.array(image, dtype=np.uint8, copy=True), x, y, angle))
        except (TypeError, ValueError):
            self.complete = False
        if gc is not self.gc:
            self.complete = False
        return self.core.draw_text_image(image, x, y, angle, gc)

    def __getattr__(self, name):
        self.complete = False
        return getattr(self.core, name)


class TextCachingRenderer(RendererAgg):
    """An Agg renderer that blends the glyph images of a text it has drawn before instead of redrawing them.

    Parameters
    ----------
    width, height : int
        Size of the canvas in device pixels.
    dpi : float
    max_texts : int, default 4096
        How many drawn texts are kept; the least recently used is forgotten first.

    Attributes
    ----------
    hits, misses : int
        Texts drawn from the cache and texts rasterized (counted over the renderer's life).
    """

    def __init__(self, width, height, dpi, max_texts: int = 4096):
        super().__init__(width, height, dpi)
        if not (isinstance(max_texts, (int, np.integer)) and max_texts >= 0):
            raise ValueError(f"max_texts must be a non-negative integer, got {max_texts!r}")
        self.max_texts = int(max_texts)
        self._texts: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def _text_key(self, gc, x, y, s, prop, angle, ismath, mtext) -> tuple:
        """Everything that decides the glyph images of one ``draw_text`` call."""
        font = (findfont(prop), tuple(prop.get_family()), prop.get_style(), prop.get_variant(), prop.get_weight(),
                prop.get_stretch(), float(prop.get_size_in_points()), prop.get_math_fontfamily())
        shaping = (None if mtext is None else
                   (repr(getattr(mtext, "get_fontfeatures", lambda: None)()),
                    repr(getattr(mtext, "get_language", lambda: None)())))
        return (s, repr(ismath), font, float(x), float(y), float(angle), bool(gc.get_antialiased()),
                float(self.dpi), float(self.height), shaping, _text_rc())

    def draw_text(self, gc, x, y, s, prop, angle, ismath=False, mtext=None):
        # docstring inherited
        key = self._text_key(gc, x, y, s, prop, angle, ismath, mtext)
        glyphs = self._texts.get(key)
        if glyphs is not None:
            self.hits += 1
            self._texts.move_to_end(key)
            for image, gx, gy, gangle in glyphs:
                self._renderer.draw_text_image(image, gx, gy, gangle, gc)
            return
        self.misses += 1
        recorder = _GlyphRecorder(self._renderer, gc)
        self._renderer = recorder
        try:
            super().draw_text(gc, x, y, s, prop, angle, ismath=ismath, mtext=mtext)
        finally:
            self._renderer = recorder.core
        if recorder.complete and self.max_texts:
            self._texts[key] = tuple(recorder.glyphs)
            while len(self._texts) > self.max_texts:
                self._texts.popitem(last=False)


class PanelCanvas(FigureCanvasAgg):
    """A ``FigureCanvasAgg`` drawing with a :class:`TextCachingRenderer`.

    The renderer is kept while the canvas size, the dpi and the text rcParams stay the same.
    A new one is made when the text rcParams change: matplotlib keeps the sizes of the texts
    measured by a renderer, and an old renderer would place texts as they measured under the
    old settings, where ``savefig`` (always a new renderer) measures them anew.
    """

    def get_renderer(self):
        width, height = self.get_width_height(physical=True)
        key = (width, height, self.figure.dpi, _text_rc())
        renderer = getattr(self, "renderer", None)
        if not (isinstance(renderer, TextCachingRenderer) and getattr(self, "_panel_key", None) == key):
            self.renderer = TextCachingRenderer(width, height, self.figure.dpi)
            self._panel_key = key
        return self.renderer
