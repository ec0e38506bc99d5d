"""The report finalizer: ``<out>/report.html``, one self-contained page over a run.

``write_report(summary, out_dir)`` reads what the run exported (docs/outputs.md, "What
the report reads"): ``<out>/<seq>/metrics.json``, ``<out>/<seq>/fit.json``,
``<out>/<seq>/parts.json``, ``<out>/<seq>/params.npz`` and ``<out>/<seq>/render.png``, each
optional, plus the runner's summary dict. Per sequence it shows the key-frame renders, the
paper's Figure 6 (drift and 50/75/95 percentile Hausdorff per frame, SMPL body dotted, CMesh
solid) or, without ground truth, the fit residuals, where the fit contradicts the depth
(fit.json's free-space share per frame, with or without ground truth), a Table-1 style
table, where the tracked body is off per body
part (parts.json: each part's mean distance to the ground truth, and the worst parts per
frame), a warning when frame 0's automatic start hardly told front from back (params.npz
``heading_margin``), flagged frames, the segmentation leftovers
triangulate dropped (params.npz ``leftover_px``), and time per stage with cache hits;
failed sequences with their errors. Images are inlined as data: URIs and plots as SVG;
a Content-Security-Policy forbids every network fetch, so the page renders offline.
A small inline script sets ``#report-status[data-ready="1"]`` once every plot has drawn
its lines and every image has decoded (what the browser test waits for), and reports
any failure with ``console.error``.
"""

from __future__ import annotations

import base64
import html
import json
import shlex
import zipfile
from datetime import datetime
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from runner.codec import atomic_write_bytes
from stages.body.model import heading_kind
from stages.evaluate.svgplot import Series, line_plot
from stages.evaluate.style import PAGE_CSS, PAGE_SCRIPT
from stages.track.chain import CANDIDATE_WORDS, HEADING_WARN_MARGIN, heading_words

KEYS = ("95", "75", "50")
COLORS = {"95": "#d62728", "75": "#1f4fd6", "50": "#c000c0", "drift": "#222222"}
STATUSES = ("done", "cached", "failed", "skipped")
FREE_SPACE_WARN = 0.05  # a frame whose body has more of its in-image surface in seen free space is listed


def _mm(v: Any) -> str:
    v = _num(v)
    return "–" if v is None else f"{1000.0 * v:.2f}"


def _pct(v: Any) -> str:
    v = _num(v)
    return "–" if v is None else f"{v:.2f}%"


def _ranges(idx: Sequence[int]) -> str:
    """"0-3, 7, 9-10" from sorted frame indices."""
    out, idx = [], list(idx)
    i = 0
    while i < len(idx):
        j = i
        while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1:
            j += 1
        out.append(str(idx[i]) if i == j else f"{idx[i]}-{idx[j]}")
        i = j + 1
    return ", ".join(out)


def load_export(seq_dir: Path) -> dict[str, Any]:
    """What the run exported for one sequence.

    Returns
    -------
    {"metrics": dict | None, "parts": dict | None, "fit": dict | None, "params": {key: array} |
     None, "render": PNG bytes | None, "problems": [str]}: a file that is present but
    unreadable is None and named in problems (the page says so instead of failing the whole
    report). ``metrics`` is metrics.json, or without it (no ground truth) fit.json.
    """
    out: dict[str, Any] = {"metrics": None, "parts": None, "fit": None, "params": None, "render": None,
                           "problems": []}
    p, r = seq_dir / "params.npz", seq_dir / "render.png"

    def figures_layout(d: Any) -> str | None:  # metrics.json's and fit.json's top-level shape
        if isinstance(d, dict) and isinstance(d.get("per_frame"), dict) and isinstance(d.get("body"), dict):
            return None
        if isinstance(d, dict) and "per_frame" in d and "body" in d:
            return "body and per_frame must be objects"
        return f"got {sorted(d) if isinstance(d, dict) else type(d).__name__}"

    def parts_layout(d: Any) -> str | None:
        return None if isinstance(d, dict) and isinstance(d.get("parts"), list) else "no list of parts"

    for key, name, problem in (("fit", "fit.json", figures_layout), ("parts", "parts.json", parts_layout),
                               ("metrics", "metrics.json", figures_layout)):  # metrics.json: with ground truth
        f = seq_dir / name
        try:
            if f.is_file():
                data = json.loads(f.read_text(encoding="utf-8"))
                wrong = problem(data)
                if wrong is not None:
                    raise ValueError(f"not a {name} layout ({wrong})")
                out[key] = data
        except (OSError, ValueError) as exc:
            out["problems"].append(f"{name}: {exc}")
    if not (seq_dir / "metrics.json").is_file() and out["fit"] is not None:
        out["metrics"] = out["fit"]  # without ground truth: the fit figures, in the same shape
    try:
        if p.is_file():
            with np.load(p, allow_pickle=False) as z:
                out["params"] = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        out["problems"].append(f"{p.name}: {exc}")
    if r.is_file():
        data = r.read_bytes()
        if data.startswith(b"\x89PNG\r\n\x1a\n"):
            out["render"] = data
        else:
            out["problems"].append(f"{r.name}: not a PNG file ({len(data)} bytes)")
    return out


def stage_rows(steps: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per stage (in order of first appearance): step counts by status and total seconds."""
    rows: dict[str, dict[str, Any]] = {}
    for s in steps:
        r = rows.setdefault(s["stage"], {"stage": s["stage"], "steps": 0, "seconds": 0.0, **{k: 0 for k in STATUSES}})
        r["steps"] += 1
        r["seconds"] += float(s.get("seconds") or 0.0)
        if s.get("status") in STATUSES:
            r[s["status"]] += 1
    return list(rows.values())


def timing_table(steps: Sequence[Mapping[str, Any]]) -> str:
    """HTML table of time per stage and cache hits (cached / (done + cached))."""
    rows = stage_rows(steps)
    if not rows:
        return "<p class='muted'>no steps recorded</p>"
    body = []
    for r in rows:
        ran = r["done"] + r["cached"]
        hits = f"{r['cached']}/{ran}" if ran else "–"
        body.append(f"<tr><td>{html.escape(r['stage'])}</td><td>{r['steps']}</td><td>{r['done']}</td>"
                    f"<td>{r['cached']}</td><td>{r['failed']}</td><td>{r['skipped']}</td><td>{hits}</td>"
                    f"<td>{r['seconds']:.2f}</td></tr>")
    tot = {k: sum(r[k] for r in rows) for k in ("steps", "seconds", *STATUSES)}
    ran = tot["done"] + tot["cached"]
    body.append(f"<tr class='total'><td>all</td><td>{tot['steps']}</td><td>{tot['done']}</td><td>{tot['cached']}</td>"
                f"<td>{tot['failed']}</td><td>{tot['skipped']}</td><td>{tot['cached']}/{ran}</td>"
                f"<td>{tot['seconds']:.2f}</td></tr>")
    return ("<table class='timing'><thead><tr><th>stage</th><th>steps</th><th>done</th><th>cached</th>"
            "<th>failed</th><th>skipped</th><th>cache hits</th><th>seconds (summed over steps)</th></tr></thead><tbody>"
            + "".join(body) + "</tbody></table>")


def error_list(steps: Sequence[Mapping[str, Any]]) -> str:
    """HTML list of failed steps with their errors."""
    failed = [s for s in steps if s.get("status") == "failed"]
    if not failed:
        return ""
    items = []
    for s in failed:
        where = html.escape(s["stage"]) + ("" if s.get("frame") is None else f" frame {int(s['frame'])}")
        items.append(f"<li><b>{where}</b><pre>{html.escape(str(s.get('error') or 'no error message'))}</pre></li>")
    return "<ul class='errors'>" + "".join(items) + "</ul>"


def warning_list(steps: Sequence[Mapping[str, Any]]) -> str:
    """HTML list of what steps logged as warnings (the runner keeps them in the summary), e.g.
    a consensus mesh that fell back to the displaced body; empty when there is none."""
    items = []
    for s in steps:
        for message in s.get("warnings") or ():
            where = html.escape(s["stage"]) + ("" if s.get("group") is None else f" [{html.escape(str(s['group']))}]") \
                + ("" if s.get("frame") is None else f" frame {int(s['frame'])}")
            items.append(f"<li><b>{where}</b>: {html.escape(str(message))}</li>")
    return f"<h3>Warnings ({len(items)})</h3><ul class='warnings'>" + "".join(items) + "</ul>" if items else ""


def figure6(metrics: Mapping[str, Any]) -> list[str]:
    """The paper's Figure 6 as two SVG plots (mm): drift per transition, percentile Hausdorff per frame."""
    pf = metrics["per_frame"]
    names = [n for n in ("body", "cmesh") if n in pf]
    label = {"body": "S", "cmesh": "C"}
    drift = []
    for n in names:
        d = pf[n]["drift_m"]
        drift.append(Series(f"{label[n]} drift", range(1, len(d) + 1),
                            [None if v is None else 1000.0 * v for v in d],
                            COLORS["drift"] if n == "cmesh" else "#777777", dashed=n == "body"))
    hd = []
    for n in names:
        for k in KEYS:
            v = pf[n]["hausdorff_m"][k]
            hd.append(Series(f"{label[n]} d{k}", range(len(v)), [None if x is None else 1000.0 * x for x in v],
                             COLORS[k], dashed=n == "body"))
    return [line_plot(drift, "Mean absolute drift per frame (S = SMPL body, dotted; C = CMesh, solid)",
                      "frame (transition into it)", "drift [mm]"),
            line_plot(hd, "Percentile Hausdorff distance per frame (95 red, 75 blue, 50 magenta)",
                      "frame", "distance [mm]")]


def residual_plots(metrics: Mapping[str, Any]) -> list[str]:
    """Without ground truth: fit residual and cloud-to-surface percentiles per frame (mm)."""
    pf = metrics["per_frame"]
    series = []
    if "fit_residual_m" in pf.get("body", {}):
        r = pf["body"]["fit_residual_m"]
        series.append(Series("fit residual", range(len(r)), [None if v is None else 1000.0 * v for v in r],
                             COLORS["drift"]))
    for n, lab in (("body", "S"), ("cmesh", "C")):
        for k in KEYS:
            if n in pf and k in pf[n].get("cloud_distance_m", {}):
                v = pf[n]["cloud_distance_m"][k]
                series.append(Series(f"{lab} p{k}", range(len(v)), [None if x is None else 1000.0 * x for x in v],
                                     COLORS[k], dashed=n == "body"))
    return [line_plot(series, "Fit residuals per frame: input points to surface (S dotted, C solid)",
                      "frame", "distance [mm]")]


def table1_row(metrics: Mapping[str, Any]) -> list[str]:
    """Table-1 cells (reduction %, drift then d95, d75, d50) of one sequence; '–' without CMesh or gt."""
    red = metrics.get("reduction_pct") or {}
    return [_pct(red.get("drift"))] + [_pct(red.get(k)) for k in KEYS]


def figures_table(metrics: Mapping[str, Any]) -> str:
    """Per-sequence table of absolute figures (mm) and reduction (%)."""
    has_c = "cmesh" in metrics
    rows = []
    if "hausdorff_m" in metrics.get("body", {}):
        figs = [("mean |drift| ε̄", "drift_mean_abs_m", None, "drift")] + \
               [(f"d̄{k} Hausdorff", "hausdorff_m", k, k) for k in KEYS]
        for label, key, sub, rk in figs:
            def get(n: str) -> float | None:
                v = metrics[n][key]
                return v if sub is None else v[sub]
            cells = [_mm(get("body"))] + ([_mm(get("cmesh")), _pct(metrics["reduction_pct"][rk])] if has_c else [])
            rows.append(f"<tr><td>{label}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    else:
        if "fit_residual_m" in metrics["body"]:
            rows.append(f"<tr><td>tracker fit residual</td><td>{_mm(metrics['body'].get('fit_residual_m'))}</td>"
                        + ("<td>–</td><td>–</td>" if has_c else "") + "</tr>")
        for k in KEYS:
            b = metrics["body"]["cloud_distance_m"][k]
            cells = [_mm(b)] + ([_mm(metrics["cmesh"]["cloud_distance_m"][k]), "–"] if has_c else [])
            rows.append(f"<tr><td>input to surface p{k}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        if "free_space_share_max" in metrics["body"]:
            def share(n: str) -> str:
                v = _num(metrics[n].get("free_space_share_max")) if isinstance(metrics.get(n), dict) else None
                return "–" if v is None else f"{100 * v:.1f} %"
            cells = [share("body")] + ([share("cmesh"), "–"] if has_c else [])
            rows.append("<tr><td>surface in seen free space, worst frame</td>"
                        + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    head = "<th>figure</th><th>SMPL body [mm]</th>" + ("<th>CMesh [mm]</th><th>reduction</th>" if has_c else "")
    return f"<table class='figures'><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


PART_COLORS = ("#d62728", "#1f4fd6", "#2ca02c")  # the worst, second and third part's lines


def parts_html(parts: Mapping[str, Any], worst: int = 3) -> str:
    """Where the tracked body is off (parts.json): a table of each body part's mean distance
    to the ground truth and its worst frame (mm, the worst ``worst`` parts marked), and the
    ``worst`` parts' distance per frame as one SVG plot; '' when no part has a figure."""
    rows = [r for r in parts.get("parts", []) if r.get("mean_m") is not None]
    if not rows:
        return ""
    ranked = sorted(rows, key=lambda r: -r["mean_m"])[:worst]
    names = {r["name"] for r in ranked}
    cells = []
    for r in rows:
        cls = " class='warn'" if r["name"] in names else ""
        cells.append(f"<tr{cls}><td>{html.escape(str(r['name']))}</td><td>{_mm(r['mean_m'])}</td>"
                     f"<td>{_mm(r.get('worst_m'))}</td><td>{r.get('worst_frame', '–')}</td></tr>")
    table = ("<table class='figures'><thead><tr><th>body part</th><th>mean [mm]</th><th>worst frame [mm]</th>"
             f"<th>at frame</th></tr></thead><tbody>{''.join(cells)}</tbody></table>")
    series = [Series(str(r["name"]), range(len(r["per_frame_m"])),
                     [None if v is None else 1000.0 * v for v in r["per_frame_m"]], PART_COLORS[i % len(PART_COLORS)])
              for i, r in enumerate(ranked)]
    plot = line_plot(series, "Body parts farthest from the ground truth, per frame (legend: which)", "frame",
                     "mean distance [mm]")  # the parts' names in the title ran past the plot's width
    return ("<h3>Where the tracked body is off: each part's vertices to the nearest ground-truth vertex</h3>"
            + table + "<div class='plots'>" + plot + "</div>")


def flagged_html(export: Mapping[str, Any]) -> str:
    """Flagged frames from params.npz's ``flagged`` (T,) bool."""
    p = export.get("params")
    if p is None or "flagged" not in p:
        return "<p class='muted'>no params.npz exported: flagged frames unknown</p>"
    idx = np.flatnonzero(np.asarray(p["flagged"], bool)).tolist()
    n = len(p["flagged"])
    if not idx:
        return f"<p>flagged frames: none of {n}</p>"
    return (f"<p class='warn'>flagged frames ({len(idx)} of {n}): {html.escape(_ranges(idx))}: the tracker lost "
            "them (too few points, or a fit far worse than the sequence's usual one) and carried the body on "
            "from its prediction; check those frames' input</p>")


def _gated_frames(params: Mapping[str, Any], n: int) -> np.ndarray:
    """(n,) bool: params.npz's ``pass_gated`` (the frames the free-space gate gave to one
    pass), all False when it is absent (an older run) or not one per frame."""
    gated = np.asarray(params.get("pass_gated", np.zeros(n, bool)), bool).reshape(-1)
    return gated if gated.shape == (n,) else np.zeros(n, bool)


def passes_html(export: Mapping[str, Any]) -> str:
    """Which tracking passes made the motion, from params.npz's ``backward_weight`` (T,)
    (NaN: no backward pass, or after its window, where the forward pass alone made the
    frame; 0 after frame 0 where a tile of a tiled backward pass starts, its weight rising
    from there), ``passes`` () (3: the third pass too; absent in older runs) and
    ``pass_gated`` (T,) (the free-space gate took one pass alone at those frames, its weight
    0 or 1 there; absent in older runs)."""
    p = export.get("params")
    if p is None or "backward_weight" not in p:
        return ""
    w = np.asarray(p["backward_weight"], np.float64)
    gated = _gated_frames(p, len(w))
    if not len(w) or not np.isfinite(w[0]):
        return ("<p>tracking: one pass, forward in time (<code>track_back.enabled</code> was off; on, a "
                "backward pass is fused with it)</p>")
    n = int(np.argmin(np.isfinite(w))) if not np.isfinite(w).all() else len(w)  # the fused frames
    after = (f"; after the first {n} frames (track_back.window_frames), the forward pass alone"
             if n < len(w) else "")
    tile = np.flatnonzero((w[1:n] == 0.0) & (w[:n - 1] > 0.0) & ~gated[1:n])  # where the second tile starts
    if tile.size:
        n = int(tile[0]) + 1
        after = (f"; after the first {n} frames (track_back.window_frames), the forward pass fused with the "
                 f"backward pass restarted from its fit every {n} frames (track_back.tiled)") + after
    gate = ""
    if gated.any():
        frames = np.flatnonzero(gated)
        gate = (f"; where the passes' mean lay in space the camera saw empty, one pass alone (the free-space gate, "
                f"smooth.gate_margin): {len(frames)} frames ({_ranges(frames.tolist())})")
    ungated = np.flatnonzero(~gated[:n])  # the planned weights (the gate's own are 0 or 1)
    first, last = (w[ungated[0]], w[ungated[-1]]) if ungated.size else (w[0], w[n - 1])
    if int(np.asarray(p.get("passes", 0))) == 3:
        # one weight over the first window, less the handover's and the gate's ramps: their median
        weight = float(np.median(w[ungated])) if ungated.size else w[0]
        text = (f"tracking: three passes (forward, backward, forward again from the backward pass's first frame); "
                f"the last two fused, the backward pass's weight {weight:.2f}{after}")
        return f"<p>{html.escape(text + gate)}</p>"
    text = f"tracking: forward and backward passes, fused; the backward pass's weight {first:.2f} at the first frame"
    text += f", {last:.2f} at the last" if n > 1 else ""
    return f"<p>{html.escape(text + after + gate)}</p>"


REPORT_NAME = "report.html"  # in the output folder
SPREAD_WARN_M = 0.04  # passes farther apart than this (RMS over the body's vertices) are listed


def spread_html(export: Mapping[str, Any], warn_m: float = SPREAD_WARN_M) -> str:
    """Where the fused tracking passes disagree, from params.npz's ``pass_spread_m`` (T,)
    (metres; NaN where one pass alone made the frame; absent in older runs): a plot per
    frame (with ``pass_gated``'s frames, where the free-space gate took one pass alone,
    drawn over it) and the frames farther apart than ``warn_m``. Where two passes hold the body
    apart, at least one of them is wrong there, with or without ground truth."""
    p = export.get("params")
    if p is None or "pass_spread_m" not in p:
        return ""
    d = np.asarray(p["pass_spread_m"], np.float64)
    ok = np.isfinite(d)
    if not ok.any():
        return ""
    gated = _gated_frames(p, len(d))
    plot = ""
    if ok.sum() >= 2:  # a single point draws no line
        mm = [1000.0 * v if np.isfinite(v) else None for v in d]
        warn = [1000.0 * warn_m] * len(d)  # the threshold the text below lists frames by
        series = [Series("spread", range(len(d)), mm, COLORS["drift"]),
                  Series(f"warn: {1000 * warn_m:.0f} mm", range(len(d)), warn, "#999999", dashed=True)]
        if gated.any():  # the frames the free-space gate gave to one pass, drawn over the spread
            series.append(Series("one pass alone", range(len(d)),
                                 [m if g else None for m, g in zip(mm, gated)], COLORS["95"]))
        plot = line_plot(series, "How far apart the fused tracking passes hold the body (RMS over its vertices)",
                         "frame", "distance [mm]")
    far = np.flatnonzero(ok & (d > warn_m)).tolist()
    if far:
        took = int(gated[far].sum())
        gate = (f"; at {took} of them the fused body lay in space the camera saw empty and one pass alone was "
                f"taken (the free-space gate)" if took else "")
        text = (f"<p class='warn'>the fused passes lie more than {1000 * warn_m:.0f} mm apart at {len(far)} of "
                f"{int(ok.sum())} frames ({html.escape(_ranges(far))}): there at least one of them is wrong, often "
                f"a limb held in two places, and their mean may hold it between them{html.escape(gate)}; check "
                f"those frames</p>")
    else:
        text = (f"<p>the fused passes lie within {1000 * warn_m:.0f} mm of each other at every frame they share "
                f"(largest {1000 * float(np.nanmax(d)):.1f} mm)</p>")
    return (f"<div class='plots'>{plot}</div>" if plot else "") + text


def _num(x: Any) -> float | None:
    """A finite JSON number as a float, else None (null, text, true/false, lists, NaN)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        return None
    return float(x)


def _shares(fit: Any, name: str) -> np.ndarray | None:
    """(T,) float64 fit.json's per-frame ``free_space_share`` of ``name`` ("body" or
    "cmesh"; NaN where it is not a finite number), or None when there is no such list."""
    pf = fit.get("per_frame") if isinstance(fit, dict) else None
    part = pf.get(name) if isinstance(pf, dict) else None
    shares = part.get("free_space_share") if isinstance(part, dict) else None
    if not isinstance(shares, list):
        return None
    return np.array([_num(v) for v in shares], np.float64)  # None -> NaN


def free_space_shares(export: Mapping[str, Any]) -> np.ndarray | None:
    """(T,) float, fit.json's per-frame ``free_space_share`` of the tracked body (NaN where
    null or not a number), or None when the export has none."""
    return _shares(export.get("fit"), "body")


def free_space_html(export: Mapping[str, Any], warn: float = FREE_SPACE_WARN) -> str:
    """Where the fit contradicts the depth, from fit.json's per-frame ``free_space_share``
    (``stages.evaluate.conflict``; absent in older runs): a plot per frame (SMPL body
    dotted, CMesh solid) and the frames where more than ``warn`` of the tracked body's
    surface in the image lies in seen free space. Such a frame is wrong whatever its
    residuals say (a limb fitted where the subject has none); it needs no ground truth."""
    body = free_space_shares(export)
    if body is None:
        return ""
    fit = export["fit"]
    tol = _num(fit.get("free_space_tol_m"))
    deep = f"more than {1000 * tol:.0f} mm " if tol is not None else ""
    ok = np.isfinite(body)
    if not ok.any():
        return "<p class='muted'>free-space check: no frame's body projects into the image</p>"
    plot = ""
    if ok.sum() >= 2:
        series = []
        for n, lab in (("body", "S"), ("cmesh", "C")):
            got = _shares(fit, n)
            if got is not None:
                v = [100.0 * x if np.isfinite(x) else None for x in got]
                series.append(Series(lab, range(len(v)), v, COLORS["95"] if n == "body" else COLORS["75"],
                                     dashed=n == "body"))
        series.append(Series(f"warn: {100 * warn:.0f} %", range(len(body)), [100.0 * warn] * len(body), "#999999",
                             dashed=True))
        plot = line_plot(series, "Surface in seen free space (S dotted, C solid): where the fit contradicts the depth",
                         "frame", "share of the surface in the image [%]")
    bad = np.flatnonzero(ok & (body > warn)).tolist()
    worst = int(np.nanargmax(body))
    if bad:
        text = (f"<p class='warn'>the depth contradicts the tracked body at {len(bad)} of {int(ok.sum())} frames "
                f"({html.escape(_ranges(bad))}; worst {100 * body[worst]:.1f} % at frame {worst}): that share of its "
                f"surface in the image lies where the camera saw empty space, {deep}in front of the measured "
                f"surface or outside the subject's outline. A limb is fitted where the subject has none (drawn up "
                f"into the picture, held out, lost), however small the residuals; check those frames in "
                f"track.mcap</p>")
    else:
        text = (f"<p>the tracked body agrees with the depth: at most {100 * body[worst]:.1f} % of its surface in "
                f"the image lies in the space the camera saw empty (frame {worst}; the warning is at "
                f"{100 * warn:.0f} %)</p>")
    return (f"<div class='plots'>{plot}</div>" if plot else "") + text


def leftovers_html(export: Mapping[str, Any]) -> str:
    """Segmentation leftovers from params.npz's ``leftover_px`` (T,) int: how many frames
    had pixels dropped by triangulate (pieces apart from the subject, the floor), and the
    most in one frame; nothing when the key is absent."""
    p = export.get("params")
    if p is None or "leftover_px" not in p:
        return ""
    px = np.asarray(p["leftover_px"], np.int64)
    idx = np.flatnonzero(px > 0).tolist()
    if not idx:
        return f"<p>segmentation leftovers: none in {len(px)} frames</p>"
    return (f"<p>segmentation leftovers dropped (the floor around the feet, pieces apart from the subject) in "
            f"{len(idx)} of {len(px)} frames ({html.escape(_ranges(idx))}): {int(px.sum())} pixels, at most "
            f"{int(px.max())} in frame {int(np.argmax(px))}</p>")


def start_html(export: Mapping[str, Any]) -> str:
    """Frame 0's automatic start judged by the frames after it (params.npz's
    ``init_lookahead_m``, ``init_lookahead_from``, ``init_lookahead_kind`` and
    ``init_start``): which candidate was kept and how the others fitted; nothing without it
    (markers.json, a one-frame slice, or turned off)."""
    p = export.get("params")
    if p is None or "init_lookahead_m" not in p:
        return ""
    r = np.asarray(p["init_lookahead_m"], np.float64).reshape(-1)
    if len(r) < 2:
        return ""
    k = int(np.asarray(p.get("init_start", np.argmin(r))))
    froms = np.asarray(p.get("init_lookahead_from", np.arange(len(r))), np.int64).reshape(-1)
    kinds = np.asarray(p.get("init_lookahead_kind", np.zeros(len(r))), np.int64).reshape(-1)
    if len(froms) != len(r) or len(kinds) != len(r):  # an older params.npz: one candidate per start
        froms, kinds = np.arange(len(r)), np.zeros(len(r), np.int64)
    starts = len(set(froms.tolist()))
    what = CANDIDATE_WORDS.get(int(kinds[k]), "candidate")
    others = ", ".join(f"{1e3 * x:.2f}" for i, x in enumerate(r) if i != k)
    return (f"<p>frame 0: {len(r)} candidates from {starts} starts (the cloud sampled {starts} ways) tracked over "
            f"the next frames; kept candidate {k}, start {int(froms[k])}'s {html.escape(what)} (mean residual "
            f"{1e3 * r[k]:.2f} mm; the others {html.escape(others)} mm)</p>")


def _finite_param(export: Mapping[str, Any], key: str) -> float | None:
    """params.npz's scalar ``key`` as a float, or None when there is no params.npz, no such
    key, or the value is not finite (NaN: the tracker had nothing to say)."""
    p = export.get("params")
    if p is None or key not in p:
        return None
    x = float(np.asarray(p[key]))
    return x if np.isfinite(x) else None


def heading_html(export: Mapping[str, Any], warn_margin: float = HEADING_WARN_MARGIN) -> str:
    """Frame 0's heading from params.npz's ``heading_margin`` (the automatic start: the other
    finalist's two-sided residual over the chosen one's, each after its limb search): a
    warning below ``warn_margin``; nothing when it is absent or NaN (markers.json, a told
    heading, or both fits ended facing the same way)."""
    m = _finite_param(export, "heading_margin")
    if m is None:
        return ""
    p = export["params"]
    words = html.escape(heading_words(m))
    kept = kept_heading(p)
    said = "" if kept is None else "kept " + {"facing": "facing the camera", "away": "its back to the camera",
                                              "side-on": "side-on to the camera"}[kept] + "; "
    if m < warn_margin:
        other = {"facing": "away", "away": "facing"}.get(kept or "")
        fix = (f"if the subject had {'its back to' if other == 'away' else 'its front to'} the camera, "
               f"<code>--set track.init_heading={other}</code>, or a markers.json for frame 0, settles it" if other else
               "a markers.json for frame 0 settles it (<code>track.init_heading</code> says facing or away only)"
               if kept == "side-on" else
               "<code>--set track.init_heading=away</code> (or <code>facing</code>), or a markers.json for frame 0, "
               "settles it")
        return (f"<p class='warn'>frame 0: heading uncertain: {said}turned the other way round, the body {words} "
                f"on the first frame, so front and back may be swapped; {fix}</p>")
    return f"<p>frame 0 heading: {said}turned the other way round, the body {words}</p>"


def stature_html(export: Mapping[str, Any]) -> str:
    """The tracked shape's height from params.npz's ``stature_m`` (the rest pose, soles to
    crown: a figure to check against the subject's own); nothing when it is absent."""
    h = _finite_param(export, "stature_m")
    if h is None:
        return ""
    held = "frame 0's, held" if "frame_betas" not in export["params"] else "frame 0's; it changes over the sequence"
    return (f"<p>body shape ({held}): {h:.2f} m from the soles to the crown, standing straight (the body "
            f"model's rest pose); a subject of known height checks it</p>")


def kept_heading(params: Mapping[str, Any]) -> str | None:
    """"facing" or "away": which way frame 0's body was turned (params.npz ``poses`` row 0:
    the body's front, :func:`stages.body.model.facing`, toward the camera, camera -z, or
    away from it), or "side-on" when the front is more than 45 degrees off both (the automatic
    start's other headings); None without poses."""
    if "poses" not in params or np.asarray(params["poses"]).ndim != 2 or len(params["poses"]) == 0:
        return None
    return heading_kind(np.asarray(params["poses"], np.float64)[0])


def sequence_section(name: str, export: Mapping[str, Any], steps: Sequence[Mapping[str, Any]],
                     failed: bool, left_out: Sequence[tuple[str, list[str]]] = ()) -> str:
    """One sequence's part of the page (``left_out``: :func:`left_out_of`)."""
    anchor = "seq-" + "".join(c if c.isalnum() else "-" for c in name)
    parts = [f"<section class='sequence' id='{html.escape(anchor)}'><h2>{html.escape(name)}"
             + (" <span class='badge failed'>failed</span>" if failed else "") + "</h2>"]
    if failed:
        parts.append(error_list(steps) or "<p class='warn'>the sequence failed; no step recorded an error</p>")
    for group, members in left_out or ():
        parts.append(f"<p class='warn'>partly processed: the consensus mesh of {html.escape(group)} (and the CMesh "
                     f"figures below) was made without {html.escape(', '.join(members))}, which failed</p>")
    for problem in export.get("problems", []):
        parts.append(f"<p class='warn'>unreadable export {html.escape(problem)}</p>")
    if export.get("render") is not None:
        b64 = base64.b64encode(export["render"]).decode("ascii")
        parts.append(f"<h3>Key frames: input / body / CMesh</h3><img class='render' alt='key frames of "
                     f"{html.escape(name)}' src='data:image/png;base64,{b64}'>")
    m = export.get("metrics")
    if m is not None:
        gt = "hausdorff_m" in m.get("body", {})
        parts.append(f"<h3>{'Against ground truth' if gt else 'Fit residuals (no ground truth)'} "
                     f"({int(m['frames'])} frames)</h3>")
        parts.append(figures_table(m))
        parts.append("<div class='plots'>" + "".join(figure6(m) if gt else residual_plots(m)) + "</div>")
        if export.get("parts") is not None:
            parts.append(parts_html(export["parts"]))
    elif not failed:
        parts.append("<p class='muted'>no metrics.json (or fit.json) exported</p>")
    parts.append(heading_html(export))
    parts.append(stature_html(export))
    parts.append(start_html(export))
    parts.append(flagged_html(export))
    parts.append(passes_html(export))
    parts.append(spread_html(export))
    parts.append(free_space_html(export))
    parts.append(leftovers_html(export))
    parts.append(warning_list(steps))
    parts.append("<h3>Time per stage and cache hits</h3>" + timing_table(steps))
    parts.append("</section>")
    return "".join(parts)


def _section_or_problem(name: str, export: Mapping[str, Any], steps: Sequence[Mapping[str, Any]], failed: bool,
                        left_out: Sequence[tuple[str, list[str]]]) -> str:
    """:func:`sequence_section`, or, when an export it reads is readable but not of the
    layout it expects (a hand-edited or foreign metrics.json, fit.json or params.npz), a
    section that says so: one such file does not cost the page."""
    try:
        return sequence_section(name, export, steps, failed, left_out)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        return (f"<section class='sequence'><h2>{html.escape(name)}</h2><p class='warn'>this sequence's exports "
                f"could not be shown: {html.escape(type(exc).__name__)}: {html.escape(str(exc))}</p></section>")


def left_out_of(name: str, summary: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """The group results of sequence ``name``'s groups that were made without some member
    (the runner's ``members: succeeded``): [(group key, the members left out)], one per group."""
    mine = {str(m[name]) for m in (summary.get("groups") or {}).values() if name in m}
    found: dict[str, set[str]] = {}
    for s in summary.get("steps") or ():
        if s.get("left_out") and str(s.get("group")) in mine:
            found.setdefault(str(s["group"]), set()).update(str(m) for m in s["left_out"])
    return [(g, sorted(ms - {name})) for g, ms in sorted(found.items()) if ms - {name}]


def _first_error(steps: Sequence[Mapping[str, Any]]) -> str:
    for s in steps:
        if s.get("status") == "failed":
            where = str(s["stage"]) + ("" if s.get("frame") is None else f" frame {int(s['frame'])}")
            first = str(s.get("error") or "no error message").strip().splitlines()
            return f"{where}: {first[-1] if first else ''}"
    skipped = [s for s in steps if s.get("status") == "skipped"]
    return f"{skipped[0]['stage']}: {skipped[0].get('error') or 'skipped'}" if skipped else "failed"


def status_table(summary: Mapping[str, Any], names: Sequence[str], failed: Sequence[str],
                 exports: Mapping[str, Mapping[str, Any]],
                 left_out: Mapping[str, Sequence[tuple[str, list[str]]]]) -> str:
    """The page's first table: per sequence its input, whether it succeeded, failed (and
    why, in one line) or was only partly processed (its group's consensus mesh made without
    a member that failed), and how many warnings its steps logged."""
    steps = list(summary.get("steps") or [])
    inputs = summary.get("inputs") or {}
    rows = []
    for n in names:
        own = [s for s in steps if s.get("sequence") == n]
        warns = sum(len(s.get("warnings") or ()) for s in own)
        partial = left_out.get(n, ())
        if n in failed:
            status, note, cls = "failed", _first_error(own), "warn"
        elif partial:
            status, cls = "partly", "warn"
            note = "; ".join(f"the consensus mesh of {html.escape(g)} was made without "
                             f"{html.escape(', '.join(ms))} (failed)" for g, ms in partial)
        else:
            status, note, cls = "ok", "", ""
        if n not in failed and exports.get(n, {}).get("metrics") is not None \
                and "hausdorff_m" not in exports[n]["metrics"].get("body", {}):
            note = (note + "; " if note else "") + "no ground truth (fit residuals only)"
        share = None if n in failed else free_space_shares(exports.get(n, {}))
        if share is not None and (share > FREE_SPACE_WARN).any():
            k = int((share > FREE_SPACE_WARN).sum())
            note = (note + "; " if note else "") + f"the depth contradicts the tracked body at {k} frame{'s' * (k > 1)}"
        anchor = "seq-" + "".join(c if c.isalnum() else "-" for c in n)
        rows.append(f"<tr><td><a href='#{html.escape(anchor)}'>{html.escape(n)}</a></td>"
                    f"<td class='path'>{html.escape(str(inputs.get(n) or 'generated'))}</td>"
                    f"<td{f' class={cls!r}' if cls else ''}>{status}</td><td>{warns}</td><td>{note if status == 'partly' else html.escape(note)}"
                    "</td></tr>")
    return ("<table class='status'><thead><tr><th>sequence</th><th>input</th><th>status</th><th>warnings</th>"
            "<th>note</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>")


def _when(stamp: Any) -> str:
    """An ISO time to the second, UTC (the summary keeps microseconds)."""
    try:
        return datetime.fromisoformat(str(stamp)).strftime("%Y-%m-%d %H:%M:%S %Z").strip()
    except ValueError:
        return str(stamp)


def _duration(summary: Mapping[str, Any]) -> str:
    try:
        dt = datetime.fromisoformat(summary["finished"]) - datetime.fromisoformat(summary["started"])
        return f"{dt.total_seconds():.1f} s"
    except (KeyError, TypeError, ValueError):
        return "–"


def render_html(summary: Mapping[str, Any], exports: Mapping[str, Mapping[str, Any]]) -> str:
    """The page's HTML from the summary and each sequence's exports ({name: load_export(...)})."""
    failed = list(summary.get("failed_sequences") or [])
    names = list(dict.fromkeys(list(summary.get("sequences") or []) + failed))
    steps = list(summary.get("steps") or [])
    rows = []
    for n in names:
        m = exports.get(n, {}).get("metrics")
        gt = m is not None and "hausdorff_m" in m.get("body", {})
        cells = table1_row(m) if gt else ["–"] * 4
        why = "" if gt else "failed" if n in failed else "no ground truth" if m is not None else "no metrics exported"
        rows.append(f"<tr><td>{html.escape(n)}</td>" + "".join(f"<td>{c}</td>" for c in cells)
                    + f"<td class='muted'>{why}</td></tr>")
    table1 = ("<table class='table1'><thead><tr><th>Sequence</th><th>ε̄t</th><th>d̄95</th><th>d̄75</th><th>d̄50</th>"
              "<th></th></tr></thead><tbody>" + "".join(rows) + "</tbody></table><p class='muted'>Percentage error "
              "reduction of the reposed CMesh with respect to SMPL tracking (the paper's Table 1): 100 (body - CMesh) "
              "/ body for the mean absolute drift ε̄t and the mean 95th, 75th and 50th percentile Hausdorff distances "
              "d̄; positive: the CMesh is closer to the ground truth.</p>")
    run_steps = [s for s in steps if s.get("sequence") not in names]
    left_out = {n: left_out_of(n, summary) for n in names}
    partly = [n for n in names if n not in failed and left_out[n]]
    head = (f"<h1>Run report: {html.escape(str(summary.get('pipeline', '')))}</h1><p>started "
            f"{html.escape(_when(summary.get('started', '–')))}, finished "
            f"{html.escape(_when(summary.get('finished', '–')))}"
            f" ({_duration(summary)}); {len(names)} sequence(s), {len(failed)} failed"
            + (": " + html.escape(", ".join(failed)) if failed else "")
            + (f", {len(partly)} partly processed: " + html.escape(", ".join(partly)) if partly else "") + "</p>"
            + (f"<p class='muted'>command: <code>{html.escape(shlex.join(map(str, summary['command'])))}</code>"
               + (f"; code {html.escape(str(summary['code']))}" if summary.get("code") else "") + "</p>"
               if summary.get("command") else "")
            + status_table(summary, names, failed, exports, left_out))
    secs = [_section_or_problem(n, exports.get(n, {}), [s for s in steps if s.get("sequence") == n], n in failed,
                                left_out[n]) for n in names]
    run_part = ("<section><h2>Run-wide steps</h2>" + timing_table(run_steps) + error_list(run_steps)
                + warning_list(run_steps) + "</section>" if run_steps else "")
    csp = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'"
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
            f"<meta http-equiv='Content-Security-Policy' content=\"{csp}\">"
            f"<title>Run report</title><style>{PAGE_CSS}</style></head><body>{head}"
            f"<section><h2>Table 1</h2>{table1}</section>{''.join(secs)}{run_part}"
            f"<div id='report-status' data-ready='0'></div><script>{PAGE_SCRIPT}</script></body></html>")


def write_report(summary: dict, out_dir: Path) -> Path:
    """Write ``<out_dir>/report.html`` (atomically) and return its path.

    Parameters
    ----------
    summary : the runner's run summary: {"pipeline", "started", "finished", "sequences",
        "failed_sequences", "steps": [{"stage", "sequence", "frame", "status", "seconds", "error", "key"}]}
    out_dir : the export folder; ``<out_dir>/<seq>/{metrics.json, params.npz, render.png}`` are read when present
    """
    out_dir = Path(out_dir)
    names = list(dict.fromkeys(list(summary.get("sequences") or []) + list(summary.get("failed_sequences") or [])))
    exports = {n: load_export(out_dir / n) for n in names}
    path = out_dir / REPORT_NAME
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, render_html(summary, exports).encode("utf-8"))
    return path
