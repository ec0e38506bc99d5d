"""Inline SVG line plots for report.html: axes, ticks, legend, dashed or solid series.

A few polylines per plot do not justify matplotlib as a dependency (about 40 MB with its
fonts, not in requirements.lock); SVG is text the page embeds as it is, so the report
stays one file that renders offline. Values that are None or non-finite leave a gap.
"""

from __future__ import annotations

import html
from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class Series:
    """One line: x (K,) and y (K,) values (None or NaN: a gap), CSS colour, dashed or solid."""

    label: str
    x: Sequence[float]
    y: Sequence[float | None]
    color: str
    dashed: bool = False


def nice_ticks(lo: float, hi: float, n: int = 5, min_step: float = 0.0) -> np.ndarray:
    """(K,) float64 round tick values (1, 2 or 5 times a power of ten apart, at least
    ``min_step``) covering [lo, hi]."""
    if not np.isfinite(lo) or not np.isfinite(hi):
        raise ValueError(f"nice_ticks needs finite bounds, got {lo!r}, {hi!r}")
    if hi <= lo:
        hi = lo + (abs(lo) if lo else 1.0)
    raw = (hi - lo) / max(n, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = max(mag * min((m for m in (1.0, 2.0, 5.0, 10.0) if m * mag >= raw), default=10.0), min_step)
    start = np.floor(lo / step) * step
    stop = np.ceil(hi / step) * step
    return start + step * np.arange(int(round((stop - start) / step)) + 1)


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _segments(x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
    """Runs of consecutive finite points, each (K, 2)."""
    ok = np.isfinite(x) & np.isfinite(y)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
    return [np.stack([x[a:b], y[a:b]], axis=1) for a, b in zip(edges[::2], edges[1::2])]


CLIP_RATIO = 4.0  # a y axis is cut when the largest value is this many times the 90th percentile


def line_plot(series: Sequence[Series], title: str, xlabel: str, ylabel: str,
              width: int = 600, height: int = 280, clip: bool = True) -> str:
    """An ``<svg class="plot">`` element with one ``<polyline class="series">`` per run of finite points.

    With ``clip``, a few outlying values (the largest over ``CLIP_RATIO`` times the 90th
    percentile of all) do not set the y axis: it stops at 1.5 times that percentile, the
    points above are drawn on its top edge, and a note under the title gives the largest
    value, so that the other lines stay readable (one lost frame at 400 mm otherwise flattens
    every 10 mm line onto the axis).

    Parameters
    ----------
    series : the lines; x and y in the units the labels name
    title, xlabel, ylabel : text (escaped here)
    width, height : size in CSS pixels
    clip : cut the y axis above outliers (see above)

    Returns
    -------
    SVG markup (str); a plot with no finite value says so in place of lines
    """
    left, right, top, bottom = 62, 150, 28, 42
    pw, ph = width - left - right, height - top - bottom
    data = [(s, np.asarray(s.x, np.float64),
             np.array([np.nan if v is None else v for v in s.y], np.float64)) for s in series]
    xs = np.concatenate([x[np.isfinite(y)] for _, x, y in data]) if data else np.zeros(0)
    ys = np.concatenate([y[np.isfinite(y)] for _, _, y in data]) if data else np.zeros(0)
    out = [f'<svg class="plot" xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" role="img" aria-label="{html.escape(title)}">',
           f'<text x="{left}" y="18" class="title">{html.escape(title)}</text>']
    if len(ys) == 0:
        out.append(f'<text x="{left + 10}" y="{top + ph / 2}" class="empty">no data</text></svg>')
        return "".join(out)
    whole = bool(np.all(xs == np.round(xs)))  # frame numbers: no tick between two frames
    xt = nice_ticks(float(xs.min()), float(xs.max()), 6, 1.0 if whole else 0.0)
    q90, top_value = float(np.percentile(ys, 90)), float(ys.max())
    cut = clip and q90 > 0 and top_value > CLIP_RATIO * q90
    yt = nice_ticks(min(0.0, float(ys.min())), 1.5 * q90 if cut else top_value, 5)
    x0, x1, y0, y1 = xt[0], xt[-1], yt[0], yt[-1]
    if cut:  # the note goes in the legend column, under the series' entries
        data = [(s, x, np.minimum(y, y1)) for s, x, y in data]
        ny = top + 8 + 18 * len(data) + 10
        out.append(f'<text x="{left + pw + 12}" y="{ny}" class="tick">axis cut at {_fmt(y1)};</text>'
                   f'<text x="{left + pw + 12}" y="{ny + 14}" class="tick">values up to {_fmt(top_value)}</text>'
                   f'<text x="{left + pw + 12}" y="{ny + 28}" class="tick">drawn on its top edge</text>')

    def px(x: np.ndarray) -> np.ndarray:
        return left + (x - x0) / (x1 - x0) * pw

    def py(y: np.ndarray) -> np.ndarray:
        return top + ph - (y - y0) / (y1 - y0) * ph

    out.append(f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" class="frame"/>')
    for v in yt:
        y = py(np.array(v))
        out.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" class="grid"/>'
                   f'<text x="{left - 6}" y="{y + 4:.1f}" class="tick" text-anchor="end">{_fmt(v)}</text>')
    for v in xt:
        x = px(np.array(v))
        out.append(f'<text x="{x:.1f}" y="{top + ph + 16}" class="tick" text-anchor="middle">{_fmt(v)}</text>')
    out.append(f'<text x="{left + pw / 2}" y="{height - 6}" class="label" text-anchor="middle">'
               f'{html.escape(xlabel)}</text>'
               f'<text transform="translate(14 {top + ph / 2}) rotate(-90)" class="label" '
               f'text-anchor="middle">{html.escape(ylabel)}</text>')
    for i, (s, x, y) in enumerate(data):
        dash = ' stroke-dasharray="5 4"' if s.dashed else ""
        for seg in _segments(x, y):
            pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(px(seg[:, 0]), py(seg[:, 1])))
            if len(seg) == 1:  # a lone point still shows
                out.append(f'<circle cx="{px(seg[0, 0]):.1f}" cy="{py(seg[0, 1]):.1f}" r="2.5" '
                           f'fill="{s.color}" class="series"/>')
            else:
                out.append(f'<polyline class="series" points="{pts}" fill="none" stroke="{s.color}" '
                           f'stroke-width="2"{dash}/>')
        ly = top + 8 + 18 * i
        out.append(f'<line x1="{left + pw + 12}" x2="{left + pw + 40}" y1="{ly}" y2="{ly}" stroke="{s.color}" '
                   f'stroke-width="2"{dash}/><text x="{left + pw + 46}" y="{ly + 4}" class="legend">'
                   f'{html.escape(s.label)}</text>')
    out.append("</svg>")
    return "".join(out)
