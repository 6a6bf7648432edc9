"""The one matplotlib style of every jaxtvfc figure (host side).

The shipped style ``paper`` is package data (``jaxtvfc/styles/paper.mplstyle``): paper-sized fonts
(7-8 pt), thin lines, a light grid and the Okabe-Ito colour-blind-safe colour cycle, sized for a
two-column paper (:data:`MAX_WIDTH` = 7.2 in full width).

**Applied to the whole figure.** Importing this module changes nothing (no backend, no
``rcParams``). The first figure drawn through the views layer (:func:`styled`, :func:`context`)
applies the current style to matplotlib's global ``rcParams`` and selects the non-interactive
``Agg`` backend (:func:`apply`, once per process), so whatever a caller draws after a drawing
function returns (a legend, an annotation, a theoretical line, a whole figure of its own) is in
the same style, not in matplotlib's defaults; a script that draws with ``pyplot`` before any
views figure calls :func:`apply` itself first. The drawing functions also run under
:func:`context` (:func:`styled`), so a figure looks the same from the CLI, the paper run, the
studies and a notebook even where a caller changed ``rcParams``. ``--style NAME|FILE`` (or
:func:`set_style`) picks another: a shipped name, one of matplotlib's
(``matplotlib.style.available``) or a ``.mplstyle`` file; ``set_style("default")`` gives matplotlib's
own defaults back. Every figure saved through :func:`jaxtvfc.views.figure.save_figure`
or the paper's saver is first fitted to :data:`MAX_WIDTH` (:func:`fit_width`), its axes titles
wrapped and any axes legend that lies over data moved below its axes (:func:`tidy`), and the PNG
tagged with its title (:func:`tag_png`: the report page's caption).

Colours that carry meaning across figures (one per agent, one per resilience mode) come from
:data:`PALETTE`, the same cycle, so the style's cycle and the named colours agree; colour maps are
:data:`COLORMAPS` (sequential ``viridis``, diverging ``RdBu_r``). :func:`palette_violations` is the
check the figure tests run on every committed PNG.
"""

from __future__ import annotations

import contextlib
import functools
import struct
import textwrap
import zlib
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Optional, TypeVar

import matplotlib
import matplotlib.pyplot as plt

__all__ = ["COLORMAPS", "MAX_WIDTH", "PALETTE", "STYLE_DIR", "agent_color", "apply", "available", "context",
           "covers_data", "current", "ensure_applied", "fig_title", "fit_width", "fmt_value", "palette_violations", "png_title",
           "resolve", "set_style", "styled", "tag_png", "tidy", "wrap"]

import jaxtvfc
from jaxtvfc.views.rows import fmt_value  # noqa: F401  (re-exported: the views' one value formatter)

STYLE_DIR = Path(jaxtvfc.__file__).resolve().parent / "styles"
"""Where the shipped styles live (``jaxtvfc/styles``, package data)."""

PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
"""Okabe-Ito (colour-blind safe), the order of ``paper.mplstyle``'s cycle."""

COLORMAPS = ("viridis", "RdBu_r")
"""The colour maps of the style: sequential (heatmaps of a metric) and diverging (signed values)."""

MAX_WIDTH = 7.2
"""A two-column paper's full width [in]: no saved figure is wider."""

_state = {"style": "paper", "applied": False}
F = TypeVar("F", bound=Callable)


def agent_color(i: int) -> str:
    """The colour of agent ``i`` (0-based) in every figure."""
    return PALETTE[i % len(PALETTE)]


def available() -> list[str]:
    """The shipped style names (``paper``, ...)."""
    return sorted(p.stem for p in STYLE_DIR.glob("*.mplstyle"))


def resolve(style: Optional[str] = None) -> str:
    """A style name or file as a path or name matplotlib accepts.

    Raises:
        ScenarioError: (field ``--style``) neither a shipped style, a matplotlib style nor a file.
    """
    from jaxtvfc.errors import ScenarioError

    style = _state["style"] if style is None else str(style)
    shipped = STYLE_DIR / f"{style}.mplstyle"
    if shipped.is_file():
        return str(shipped)
    if style in plt.style.available or style == "default":
        return style
    if Path(style).is_file():
        return str(Path(style))
    raise ScenarioError("--style", f"unknown style {style!r}: one of the shipped styles {', '.join(available())}, "
                        "a matplotlib style (matplotlib.style.available) or a .mplstyle file")


def apply(style: Optional[str] = None) -> None:
    """Make ``style`` (default :func:`current`) matplotlib's global style: matplotlib's defaults,
    then the style's settings, so every later figure of the process is drawn in it."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        matplotlib.rcdefaults()
    matplotlib.use("Agg")
    plt.style.use(resolve(style))
    _state["applied"] = True


def ensure_applied() -> None:
    """:func:`apply` the current style once per process (the first views figure calls it)."""
    if not _state["applied"]:
        apply()


def set_style(style: Optional[str]) -> None:
    """Draw every later figure with ``style`` (``None``: the shipped ``paper``); checked at once."""
    style = style or "paper"
    resolve(style)
    _state["style"] = style
    apply(style)


def current() -> str:
    """The style figures are drawn with now."""
    return _state["style"]


@contextlib.contextmanager
def context(style: Optional[str] = None) -> Iterator[None]:
    """Draw inside with ``style`` (default :func:`current`); rcParams restored on the way out."""
    ensure_applied()
    with plt.style.context(resolve(style), after_reset=True):
        yield


def styled(fn: F) -> F:
    """Decorate a figure function so that it draws under :func:`context`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with context():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


# --- text -----------------------------------------------------------------------------------------


def wrap(text: str, width_in: float, fontsize: float = 8.0) -> str:
    """``text`` wrapped to lines that fit ``width_in`` inches at ``fontsize`` points (an average
    glyph is taken as 0.6 em wide: DejaVu Sans' mean width, with a margin); existing line breaks
    are kept."""
    chars = max(16, int(width_in * 72.0 / (0.6 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) if line else line for line in text.split("\n"))


def fig_title(fig) -> str:
    """The figure's title: its suptitle, else its axes' titles (``; ``-joined), else ``""``."""
    sup = getattr(fig, "_suptitle", None)
    if sup is not None and sup.get_text().strip():
        return " ".join(sup.get_text().split())
    titles = []
    for ax in fig.axes:
        for t in (ax.get_title("center"), ax.get_title("left")):
            if t.strip() and t not in titles:
                titles.append(" ".join(t.split()))
    return "; ".join(titles)


# --- saving -------------------------------------------------------------------------------------


def fit_width(fig, max_width: float = MAX_WIDTH) -> None:
    """Shrink a figure wider than ``max_width`` inches to that width (the layout engine then lays
    it out again at the new size); its height shrinks in proportion but not below 2.6 in (or its
    own height, if smaller)."""
    w, h = fig.get_size_inches()
    if w <= max_width + 1e-9:
        return
    s = max_width / w
    fig.set_size_inches(max_width, min(h, max(h * s, 2.6)))


def _box_points(box, n: int = 5):
    import numpy as np

    xs = np.linspace(box.x0 + 1, box.x1 - 1, n)
    ys = np.linspace(box.y0 + 1, box.y1 - 1, n)
    return np.array([(x, y) for x in xs for y in ys])


def covers_data(ax, box, renderer=None) -> bool:
    """Whether the display-space box ``box`` lies over data of ``ax``: a point of a line (its
    segments sampled), a scatter point, a band's area (``fill_between``) or a colour mesh.
    Shaded windows (``axvspan``: patches) and text are not data."""
    import numpy as np
    from matplotlib.collections import PathCollection, PolyCollection, QuadMesh

    def inside(pts):
        pts = np.asarray(pts, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        return bool(np.any((pts[:, 0] > box.x0 + 1) & (pts[:, 0] < box.x1 - 1) & (pts[:, 1] > box.y0 + 1)
                           & (pts[:, 1] < box.y1 - 1)))

    for ln in ax.lines:
        if not ln.get_visible() or len(ln.get_xdata()) == 0:
            continue
        v = ln.get_transform().transform(ln.get_path().vertices)
        if len(v) > 1 and len(v) < 2000:  # sample the segments: a two-point line crosses a box between its ends
            f = np.linspace(0.0, 1.0, 12)[:, None, None]
            v = (v[:-1][None] * (1 - f) + v[1:][None] * f).reshape(-1, 2)
        if inside(v):
            return True
    probe = _box_points(box)
    for c in ax.collections:
        if not c.get_visible():
            continue
        if isinstance(c, QuadMesh):
            return True
        if isinstance(c, PathCollection) and len(np.asarray(c.get_offsets())):
            if inside(c.get_offset_transform().transform(c.get_offsets())):
                return True
        elif isinstance(c, PolyCollection):
            tr = c.get_transform()
            for path in c.get_paths():
                if np.asarray(path.vertices).size and path.transformed(tr).contains_points(probe).any():
                    return True
    return False


def _fit_text(t, length_px: float, renderer, vertical: bool = False) -> None:
    """Wrap a text artist so that it is at most ``length_px`` long (measured as drawn)."""
    text = t.get_text()
    if not text or "$" in text or "\n" in text or length_px <= 0:
        return
    box = t.get_window_extent(renderer)
    size = box.height if vertical else box.width
    if size <= length_px:
        return
    chars = max(12, int(len(text) * length_px / size * 0.95))
    t.set_text(textwrap.fill(" ".join(text.split()), chars))


def tidy(fig) -> None:
    """What every saved figure gets: an axes legend that lies over data (:func:`covers_data`)
    moved below its axes (figures with a layout engine), then axes titles wrapped to 1.2 x their
    axes' width (a title may reach over the margins) and axis labels to their axes' length, as
    drawn."""
    engine = fig.get_layout_engine()
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    if engine is not None:
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is None or not leg.get_visible():
                continue
            anchor = leg.get_bbox_to_anchor().transformed(ax.transAxes.inverted())
            if anchor.y1 <= 0.0 or anchor.x0 >= 1.0:  # placed outside the axes already
                continue
            if not covers_data(ax, leg.get_window_extent(r), r):
                continue
            handles, labels = list(leg.legend_handles), [tx.get_text() for tx in leg.get_texts()]
            size = leg.get_texts()[0].get_fontsize() if labels else None
            tight = ax.get_tightbbox(r)
            box = ax.get_window_extent(r)
            below = (tight.y0 - box.y0) / max(box.height, 1.0) - 0.02
            widths = [a.get_window_extent(r).width for a in fig.axes]
            ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, below), ncol=min(2, len(labels)),
                      frameon=False, fontsize=size)
            fig.canvas.draw()
            if any(a.get_window_extent(r).width < 0.6 * w for a, w in zip(fig.axes, widths)):
                ax.legend_ = leg  # below, it would squeeze the panels: keep the drawing function's choice
                fig.canvas.draw()
        fig.canvas.draw()
    for _ in range(2):  # wrapping moves the layout: measure again once
        for ax in fig.axes:
            if ax.get_label() == "<colorbar>":
                continue
            box = ax.get_window_extent(r)
            _fit_text(ax.title, 1.2 * box.width, r)
            _fit_text(ax.xaxis.label, 1.1 * box.width, r)
            _fit_text(ax.yaxis.label, 1.05 * box.height, r, vertical=True)
        fig.canvas.draw()


def tag_png(path, title: str) -> None:
    """Add a PNG ``tEXt`` chunk ``Title`` (the report page's caption) to a PNG, in place: the
    chunk goes after ``IHDR``, so the bytes stay deterministic; a previous ``Title`` is replaced."""
    from jaxtvfc.io import atomic_write_bytes

    p = Path(path)
    data = p.read_bytes()
    if not title or data[:8] != b"\x89PNG\r\n\x1a\n":
        return
    chunks, pos = [], 8
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        chunk = data[pos:pos + 12 + n]
        if not (kind == b"tEXt" and data[pos + 8:pos + 14] == b"Title\x00"):
            chunks.append(chunk)
        pos += 12 + n
    body = b"Title\x00" + title.encode("latin-1", "replace")
    text = struct.pack(">I", len(body)) + b"tEXt" + body + struct.pack(">I", zlib.crc32(b"tEXt" + body) & 0xFFFFFFFF)
    atomic_write_bytes(p, data[:8] + chunks[0] + text + b"".join(chunks[1:]))


def png_title(path) -> str:
    """The ``Title`` text of a PNG (:func:`tag_png`), ``""`` if none."""
    data = Path(path).read_bytes()
    pos = 8
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        if data[pos + 4:pos + 8] == b"tEXt" and data[pos + 8:pos + 14] == b"Title\x00":
            return data[pos + 14:pos + 8 + n].decode("latin-1")
        if data[pos + 4:pos + 8] == b"IDAT":
            break
        pos += 12 + n
    return ""


# --- the palette check ----------------------------------------------------------------------------


def _palette_points():
    import numpy as np

    from matplotlib.colors import to_rgb

    pts = [np.array(to_rgb(c)) * 255 for c in PALETTE]
    for name in COLORMAPS:
        cm = plt.get_cmap(name)
        pts += list(cm(np.linspace(0, 1, 64))[:, :3] * 255)
    return np.array(pts)


def palette_violations(path, *, sat_min: float = 0.25, share_min: float = 0.002, tol: float = 24.0):
    """The dominant colours of a PNG that are not the style's: ``[(rgb, share), ...]``.

    A pixel counts when it is coloured (HSV saturation >= ``sat_min`` and value >= 0.2: greys,
    black and white are always allowed). Coloured pixels are binned to 8 levels per channel; a
    bin holding at least ``share_min`` of the image's coloured pixels is dominant. It is allowed
    when its mean colour lies within ``tol`` (RGB units, 0-255) of a line between two allowed
    colours or between an allowed colour and white, black or mid grey: the allowed colours are
    :data:`PALETTE` and 64 samples of each of :data:`COLORMAPS`; the lines cover transparent fills
    over white, antialiased edges and hatching over a colour-map cell.
    """
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB"), dtype=float)
    px = img.reshape(-1, 3)
    mx, mn = px.max(axis=1), px.min(axis=1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0.0)
    col = px[(sat >= sat_min) & (mx >= 0.2 * 255)]
    if col.size == 0:
        return []
    bins = (col // 32).astype(int)
    keys = bins[:, 0] * 64 + bins[:, 1] * 8 + bins[:, 2]
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    share = counts / len(col)
    allowed = _palette_points()
    anchors = np.vstack([allowed, [[255.0] * 3, [0.0] * 3, [128.0] * 3]])
    out = []
    for k in np.nonzero(share >= share_min)[0]:
        c = col[inv == k].mean(axis=0)
        # distance from c to each segment allowed[i] -> anchors[j]
        a = allowed[:, None, :]
        b = anchors[None, :, :]
        ab = b - a
        t = np.clip(((c - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-9), 0.0, 1.0)
        d = np.linalg.norm(a + t[..., None] * ab - c, axis=-1)
        if d.min() > tol:
            out.append((tuple(int(round(v)) for v in c), float(share[k])))
    return out
