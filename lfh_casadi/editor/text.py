"""Fast monospace text for the editor window: :class:`MonoText` and its glyph atlas.

Matplotlib's ``Text`` renders glyph by glyph in Python (~0.2 ms a character
with the Agg renderer), which made the editor's info line the costliest
thing to redraw. :class:`MonoText` draws one line of monospace text as a
single image gathered with numpy from a per-size, per-dpi atlas of glyph
cells (:class:`_GlyphAtlas`, each glyph rendered once by matplotlib's own
text code on an offscreen Agg figure).
"""

from __future__ import annotations

import numpy as np
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.font_manager import FontProperties, findfont, get_font
from matplotlib.transforms import Bbox, IdentityTransform

from lfh_casadi.errors import ValidationError


class _GlyphAtlas:
    """Alpha bitmaps of monospace characters, one cell per character, for one size and dpi.

    Rendered with matplotlib's own text code on an offscreen Agg figure, once
    per character; a string is then one numpy gather of its cells.
    """

    def __init__(self, size_pt: float, dpi: float) -> None:
        self.prop = FontProperties(family="monospace", size=size_pt)
        self.dpi = dpi
        font = get_font(findfont(self.prop))
        font.set_size(size_pt, dpi)
        px = size_pt * dpi / 72.0
        #: cell width: the hinted advance [px]
        self.width = max(1, int(round(font.load_char(ord("M")).horiAdvance / 64.0)))
        #: rows below the baseline, and the cell height [px]
        self.descent = int(np.ceil(-font.descender / font.units_per_EM * px)) + 1
        self.height = int(np.ceil(font.ascender / font.units_per_EM * px)) + 1 + self.descent
        self.index: dict[str, int] = {}
        self.cells = np.zeros((0, self.height, self.width), dtype=np.uint8)
        self._add(" " + "".join(chr(c) for c in range(33, 127)) + "ρσ±→×÷…")

    def _add(self, chars: str) -> None:
        chars = "".join(dict.fromkeys(c for c in chars if c not in self.index))
        if not chars:
            return
        w, h = self.width, self.height
        fig = Figure(figsize=(len(chars) * w / self.dpi, h / self.dpi), dpi=self.dpi)
        canvas = FigureCanvasAgg(fig)
        fig.patch.set_alpha(0.0)
        for k, c in enumerate(chars):
            fig.text(k * w, self.descent, c, fontproperties=self.prop, color="k",
                     va="baseline", ha="left", transform=IdentityTransform())
        canvas.draw()
        alpha = np.asarray(canvas.buffer_rgba())[:h, : len(chars) * w, 3]
        cells = alpha.reshape(h, len(chars), w).transpose(1, 0, 2)
        base = len(self.index)
        self.index.update((c, base + k) for k, c in enumerate(chars))
        self.cells = np.concatenate([self.cells, cells])

    def render(self, text: str) -> np.ndarray:
        """(height, width * len(text)) alpha of ``text``, top row first."""
        missing = [c for c in text if c not in self.index]
        if missing:
            self._add("".join(missing))
        idx = np.fromiter((self.index[c] for c in text), dtype=np.intp, count=len(text))
        return self.cells[idx].transpose(1, 0, 2).reshape(self.height, -1)


_ATLASES: dict[tuple[float, float], _GlyphAtlas] = {}


def _atlas(size_pt: float, dpi: float) -> _GlyphAtlas:
    key = (float(size_pt), float(dpi))
    if key not in _ATLASES:
        _ATLASES[key] = _GlyphAtlas(*key)
    return _ATLASES[key]


class MonoText(Artist):
    """One line of monospace text drawn as one image from a glyph atlas.

    Matplotlib's ``Text`` renders glyph by glyph in Python (~0.2 ms a
    character with the Agg renderer); a 70-character info line cost 14 ms
    per redraw. This artist gathers cached glyph cells with numpy and draws
    them with a single ``draw_image`` (well under 1 ms), at the price of no
    kerning and whole-pixel advances (irrelevant for a monospace font).

    Parameters
    ----------
    x, y
        Anchor in ``transform`` coordinates.
    size_pt
        Font size [pt].
    color
        Text colour.
    va
        Vertical alignment of the anchor: ``"baseline"``, ``"center"``, ``"top"``.
    transform
        Default: the figure's ``transFigure``.
    """

    def __init__(self, fig, x: float, y: float, text: str = "", size_pt: float = 9.0,
                 color="k", va: str = "baseline", transform=None) -> None:
        super().__init__()
        if va not in ("baseline", "center", "top"):
            raise ValidationError("va", f"expected 'baseline', 'center' or 'top', got {va!r}")
        self.set_figure(fig)
        self.set_transform(fig.transFigure if transform is None else transform)
        self._xy = (float(x), float(y))
        self._text = str(text)
        self._size = float(size_pt)
        self._rgba = to_rgba(color)
        self._va = va

    def get_text(self) -> str:
        """Return the text."""
        return self._text

    def set_text(self, text: str) -> None:
        """Replace the text."""
        self._text = str(text)
        self.stale = True

    def set_color(self, color) -> None:
        """Change the text colour."""
        self._rgba = to_rgba(color)
        self.stale = True

    def warm(self, dpi: float) -> None:
        """Render the atlas for this size at ``dpi`` now (not at the first redraw)."""
        _atlas(self._size, dpi)

    def _place(self, dpi: float) -> tuple[_GlyphAtlas, int, int]:
        atlas = _atlas(self._size, dpi)
        x, y = self.get_transform().transform(self._xy)
        if self._va == "baseline":
            y -= atlas.descent
        elif self._va == "center":
            y -= 0.5 * atlas.height
        else:
            y -= atlas.height
        return atlas, int(round(x)), int(round(y))

    def get_window_extent(self, renderer=None) -> Bbox:
        """Bounding box in display pixels."""
        atlas, x, y = self._place(self.get_figure(root=True).dpi)
        return Bbox.from_bounds(x, y, atlas.width * len(self._text), atlas.height)

    def draw(self, renderer) -> None:
        """Draw the text as one image."""
        if not self.get_visible() or not self._text:
            return
        atlas, x, y = self._place(renderer.dpi)
        alpha = atlas.render(self._text)[::-1]   # draw_image's first row is the bottom one
        img = np.empty(alpha.shape + (4,), dtype=np.uint8)
        r, g, b, a = self._rgba
        img[..., 0], img[..., 1], img[..., 2] = (int(round(255 * c)) for c in (r, g, b))
        img[..., 3] = alpha if a >= 1.0 else (alpha * a).astype(np.uint8)
        gc = renderer.new_gc()
        try:
            renderer.draw_image(gc, x, y, img)
        finally:
            gc.restore()
        self.stale = False
