"""report.html (issue 7): content from exports and summary; headless Chromium, offline, no console errors."""

import json
import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from runner.types import Mesh
from stages.evaluate import evaluate, params, render, report
from stages.o3d import o3d

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WINDOW = (1400, 4000)
META = {"camera": {"width": 256, "height": 212, "fx": 182.0, "fy": 182.0, "cx": 128.0, "cy": 102.0}}


def _need_chromium():
    if CHROMIUM is None:
        if os.environ.get("CI") == "true":
            pytest.fail("chromium is not installed, and CI must not skip the report browser test")
        pytest.skip("chromium is not installed (Debian package 'chromium'; .ci/run installs it)")


def _chromium(url, tmp_path, *mode):
    """Run headless Chromium with networking off; returns (stdout, stderr)."""
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    profile.mkdir()
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0",
           "--host-resolver-rules=MAP * ~NOTFOUND", "--proxy-server=127.0.0.1:9", "--proxy-bypass-list=<-loopback>",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", "--force-device-scale-factor=1", "--hide-scrollbars",
           "--virtual-time-budget=5000", *mode, url]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return res.stdout, res.stderr


def _console_lines(stderr):
    """The page's console lines; Chromium's own pages (``chrome://``, e.g. its "slow network"
    notice on a host with no network at all) are not the report's."""
    return [ln for ln in stderr.splitlines() if ":CONSOLE" in ln and "chrome://" not in ln]


def _status(dom):
    m = re.search(r'<div id="report-status"([^>]*)>', dom)
    return dict(re.findall(r'data-([\w-]+)="([^"]*)"', m.group(1))) if m else {}


def _sphere(c, r=0.3):
    s = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=16)
    return Mesh(np.asarray(s.vertices) + c, np.asarray(s.triangles))


def _export_run(out, rng, T=40):
    """A run's exports: seqA with gt and CMesh, seqB without gt, seqC failed; and the summary."""
    base = rng.normal(scale=0.2, size=(400, 3)) + [0, 0, 2.5]
    gt = [base + [0.002 * t, 0, 0] for t in range(T)]
    body = [g + rng.normal(scale=0.01, size=g.shape) for g in gt]
    cmesh = [g + rng.normal(scale=0.004, size=g.shape) for g in gt]
    state = [{"pose": np.zeros(72), "betas": np.zeros(10), "trans": np.zeros(3), "joints": np.zeros((24, 3)),
              "flagged": np.array(t in (5, 6, 7, 20)), "residual_m": np.array(0.003 + 0.0001 * t),
              "leftover_px": np.array(120 * (t in (2, 3, 30)) + 40 * (t == 3), np.int64)} for t in range(T)]
    spheres = [_sphere([0.01 * t, 0, 2.5]) for t in range(T)]
    for name in ("seqA", "seqB"):
        d = out / name
        d.mkdir(parents=True)
        p = params.params_arrays(state, 30.0, "toy:0123")
        np.savez(d / "params.npz", **p)
        png = render.run(render.RenderParams(), cloud=spheres, body=spheres, cmesh_posed=spheres, meta=META)["sheet"]
        (d / "render.png").write_bytes(png)
    m = evaluate.evaluate_gt(body, cmesh, gt)
    (out / "seqA" / "metrics.json").write_text(json.dumps(m))
    m_b = evaluate.evaluate_residuals(spheres, None, spheres, state)
    (out / "seqB" / "fit.json").write_text(json.dumps(m_b))  # no gt/: fit.json, not metrics.json
    steps = [{"stage": "triangulate", "sequence": "seqA", "frame": t, "status": "cached" if t < 30 else "done",
              "seconds": 0.02, "error": None, "key": f"k{t}"} for t in range(T)]
    steps += [{"stage": "evaluate", "sequence": "seqA", "frame": None, "status": "done", "seconds": 1.5,
               "error": None, "key": "e"},
              {"stage": "track", "sequence": "seqC", "frame": 3, "status": "failed", "seconds": 0.4,
               "error": "ValueError: bad <frame> & worse", "key": "t"},
              {"stage": "body_model", "sequence": None, "frame": None, "status": "cached", "seconds": 0.0,
               "error": None, "key": "b"},
              {"stage": "poisson", "sequence": None, "frame": None, "group": "toy", "status": "done", "seconds": 2.0,
               "error": None, "key": "p", "warnings": ["surface <lost> parts [4]; the body stands"]},
              {"stage": "track", "sequence": "seqA", "frame": 7, "status": "done", "seconds": 0.5,
               "error": None, "key": "t7", "warnings": ["few points"]}]
    summary = {"pipeline": "pipeline.yaml", "started": "2026-12-13T04:00:00+00:00",
               "finished": "2026-12-13T04:02:00+00:00", "sequences": ["seqA", "seqB", "seqC"],
               "failed_sequences": ["seqC"], "steps": steps}
    return summary, m


def test_report_content_from_exports_and_summary(tmp_path):
    summary, m = _export_run(tmp_path, np.random.default_rng(0))
    path = report.write_report(summary, tmp_path)
    assert path == tmp_path / "report.html"
    page = path.read_text(encoding="utf-8")
    # Table 1: seqA's reductions, formatted from metrics.json
    assert f"{m['reduction_pct']['95']:.2f}%" in page and f"{m['reduction_pct']['drift']:.2f}%" in page
    assert page.count("data:image/png;base64,") == 2
    assert page.count('<svg class="plot"') == 3  # Figure 6 (2) for seqA, residuals (1) for seqB
    assert "flagged frames (4 of 40): 5-7, 20" in page
    assert "in 3 of 40 frames (2-3, 30): 400 pixels, at most 160 in frame 3" in page
    assert "30/40" in page  # seqA triangulate cache hits
    assert "bad &lt;frame&gt; &amp; worse" in page and "<frame>" not in page
    assert "Run-wide steps" in page and "body_model" in page
    # step warnings: the group step's among the run-wide steps, a frame's in its sequence
    assert "<b>poisson [toy]</b>: surface &lt;lost&gt; parts [4]; the body stands" in page
    assert "<b>track frame 7</b>: few points" in page and page.count("Warnings (1)") == 2
    # nothing the page could fetch: no external src/href, a CSP that forbids it
    assert not re.search(r'(src|href)\s*=\s*["\']?(https?:|//)', page)
    assert "default-src 'none'" in page


def test_the_page_opens_with_each_sequences_status(tmp_path):
    """The status table first: each sequence's input, ok / failed (its error in one line) /
    partly processed (its subject's consensus mesh made without a member that failed), and
    its warnings; Table 1 says why a row has no figures; the member left out is named in the
    partly processed sequence's own section too."""
    summary, _ = _export_run(tmp_path, np.random.default_rng(0))
    summary["inputs"] = {"seqA": "/data/takes/seqA", "seqB": None, "seqC": "/data/takes/seqC"}
    summary["groups"] = {"source.meta.subject": {"seqA": "ann", "seqB": "bob", "seqC": "ann"}}
    summary["steps"].append({"stage": "retrieve", "sequence": None, "frame": None, "group": "ann", "status": "done",
                             "seconds": 0.1, "error": None, "key": "r", "left_out": ["seqC"],
                             "warnings": ["seqC left out of retrieve[group ann]: it needs smooth[seqC] (skipped)"]})
    page = report.write_report(summary, tmp_path).read_text(encoding="utf-8")
    table = page[page.index("<table class='status'>"):page.index("</table>", page.index("<table class='status'>"))]
    rows = [table.index(f"<a href='#seq-{n}'>") for n in ("seqA", "seqB", "seqC")]
    assert rows == sorted(rows)
    assert "/data/takes/seqA" in table and "generated" in table
    assert "partly</td><td>1</td><td>the consensus mesh of ann was made without seqC (failed)" in table
    assert "failed</td><td>0</td><td>track frame 3: ValueError: bad &lt;frame&gt; &amp; worse" in table
    assert "no ground truth (fit residuals only)" in table  # seqB
    assert "1 failed: seqC, 1 partly processed: seqA" in page
    assert "partly processed: the consensus mesh of ann (and the CMesh figures below) was made without seqC" in page
    t1 = page[page.index("<table class='table1'>"):]
    assert "<td class='muted'>no ground truth</td>" in t1 and "<td class='muted'>failed</td>" in t1
    assert "started 2026-12-13 04:00:00 UTC" in page
    summary["command"], summary["code"] = ["python", "-m", "runner", "run", "p.yaml", "--set", "a.b=c d"], "0123abcd"
    page = report.write_report(summary, tmp_path).read_text(encoding="utf-8")
    assert "command: <code>python -m runner run p.yaml --set &#x27;a.b=c d&#x27;</code>; code 0123abcd" in page


def test_frame_axes_tick_whole_frames():
    from stages.evaluate.svgplot import Series, line_plot, nice_ticks
    np.testing.assert_array_equal(nice_ticks(0, 2, 6, 1.0), [0, 1, 2])
    np.testing.assert_array_equal(nice_ticks(0, 2, 6), [0, 0.5, 1, 1.5, 2])
    svg = line_plot([Series("a", range(3), [1.0, 2.0, 3.0], "#000")], "t", "frame", "mm")
    ticks = re.findall(r'text-anchor="middle">([^<]+)</text>', svg)
    assert ticks[:3] == ["0", "1", "2"] and "0.5" not in ticks


def test_one_outlying_frame_does_not_flatten_the_other_lines():
    from stages.evaluate.svgplot import Series, line_plot
    y = [10.0 + (t % 3) for t in range(30)]
    y[12] = 400.0  # one lost frame
    svg = line_plot([Series("a", range(30), y, "#000")], "t", "frame", "mm")
    yticks = [float(v) for v in re.findall(r'text-anchor="end">([^<]+)</text>', svg)]
    assert max(yticks) < 50 and "axis cut at" in svg and ">values up to 400<" in svg
    tops = [float(b) for a, b in re.findall(r"(\d+\.\d),(\d+\.\d)", svg)]
    assert min(tops) >= 28.0  # nothing drawn above the plot's frame (top = 28 px)
    plain = line_plot([Series("a", range(30), [10.0 + (t % 3) for t in range(30)], "#000")], "t", "frame", "mm")
    assert "axis cut" not in plain


def test_report_survives_missing_exports(tmp_path):
    summary = {"pipeline": "p", "started": "x", "finished": "y", "sequences": ["s"], "failed_sequences": [],
               "steps": []}
    page = report.write_report(summary, tmp_path).read_text(encoding="utf-8")
    assert "no metrics.json (or fit.json) exported" in page and "flagged frames unknown" in page


def test_chromium_harness_detects_console_errors_and_missing_marker(tmp_path):
    _need_chromium()
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><script>console.error('boom'); notAFunction();</script></body></html>")
    dom, err = _chromium(bad.as_uri(), tmp_path, "--dump-dom")
    assert len(_console_lines(err)) == 2
    assert _status(dom) == {}


def test_report_renders_in_headless_chromium_offline(tmp_path):
    _need_chromium()
    summary, _ = _export_run(tmp_path / "out", np.random.default_rng(1))
    path = report.write_report(summary, tmp_path / "out")
    dom, err = _chromium(path.as_uri(), tmp_path, "--dump-dom")
    assert _console_lines(err) == [], err
    status = _status(dom)
    assert status.get("ready") == "1", status
    assert int(status["plots"]) == 3 and int(status["lines"]) >= 8 + 4
    shot = tmp_path / "shot.png"
    _, err2 = _chromium(path.as_uri(), tmp_path, f"--screenshot={shot}")
    assert _console_lines(err2) == [], err2
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (WINDOW[1], WINDOW[0])
    assert img.std() > 10, "blank screenshot"
    rects = [[int(v) for v in r.split(",")] for r in status["plot-rects"].split(";")]
    assert len(rects) == 3 and all(y + h <= WINDOW[1] for x, y, w, h in rects), rects
    def inside(rect):  # the axes area only: svgplot's margins (left 62, right 150 legend, top 28, bottom 42)
        x, y, w, h = rect
        return img[y + 28:y + h - 42, x + 62:x + w - 150].astype(int)

    drift = inside(rects[0])  # Figure 6, top: drift, dark grey (S) and black (C) lines
    assert (drift.sum(-1) < 200).sum() > 150, "the drift plot shows almost no dark line pixels"
    plot = inside(rects[1])  # Figure 6, bottom: percentile Hausdorff, red / blue / magenta
    for hex_colour in (report.COLORS["95"], report.COLORS["75"], report.COLORS["50"]):
        r, g, b = (int(hex_colour[i:i + 2], 16) for i in (1, 3, 5))
        near = (np.abs(plot - [b, g, r]).sum(-1) < 40).sum()
        assert near > 150, f"the Hausdorff plot shows almost no {hex_colour} line pixels ({near})"
    # outside the plots (page margin left of them) the page is background white
    assert (img[rects[0][1]:rects[0][1] + rects[0][3], :max(rects[0][0] - 4, 1)] > 240).all()


def test_report_names_unreadable_exports_instead_of_failing(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "metrics.json").write_text("{not json")
    (d / "params.npz").write_bytes(b"PK broken")
    (d / "render.png").write_bytes(b"GIF89a")
    (d / "parts.json").write_text('{"frames": 2}')
    summary = {"pipeline": "p", "started": "x", "finished": "y", "sequences": ["s"], "failed_sequences": [],
               "steps": []}
    page = report.write_report(summary, tmp_path).read_text(encoding="utf-8")
    assert page.count("unreadable export") == 4 and "render.png: not a PNG file (6 bytes)" in page
    assert "parts.json: not a parts.json layout" in page


def test_parts_table_marks_the_worst_parts_and_plots_them():
    rows = [{"name": n, "joints": [], "vertices": 10, "mean_m": m, "worst_frame": 1, "worst_m": 2 * m,
             "per_frame_m": [0.0, 2 * m, None]}
            for n, m in (("head", 0.010), ("torso", 0.020), ("left hand", 0.150), ("right hand", 0.030),
                         ("left foot", 0.012))]
    rows.append({"name": "right foot", "joints": [], "vertices": 0, "mean_m": None, "worst_frame": None,
                 "worst_m": None, "per_frame_m": [None, None, None]})
    page = report.parts_html({"frames": 3, "parts": rows})
    assert page.count("<tr class='warn'>") == 3  # the three worst: left hand, right hand, torso
    for name in ("left hand", "right hand", "torso"):
        assert f"<tr class='warn'><td>{name}</td>" in page
    assert "<td>left hand</td><td>150.00</td><td>300.00</td><td>1</td>" in page
    assert "right foot" not in page  # no vertices, no figure
    assert page.count('<svg class="plot"') == 1
    legend = re.findall(r'class="legend">([^<]+)</text>', page)
    assert legend == ["left hand", "right hand", "torso"]  # the plotted parts, named by the legend
    assert report.parts_html({"frames": 3, "parts": rows[-1:]}) == ""


def test_start_line_names_the_kept_candidate_and_the_others():
    page = report.start_html({"params": {"init_lookahead_m": np.array([0.01612, 0.01549, 0.01694, 0.0152]),
                                         "init_lookahead_from": np.array([0, 0, 1, 2]),
                                         "init_lookahead_kind": np.array([0, 2, 0, 0]), "init_start": np.array(1)}})
    assert "4 candidates from 3 starts" in page
    assert "kept candidate 1, start 0's limb runner-up (mean residual 15.49 mm; the others 16.12, 16.94, 15.20 mm)" in page
    # a params.npz from before the rivals: one candidate per start
    page = report.start_html({"params": {"init_lookahead_m": np.array([0.01612, 0.01549, 0.01694]),
                                         "init_start": np.array(1)}})
    assert "3 candidates from 3 starts" in page and "kept candidate 1, start 1's fit (mean residual 15.49 mm" in page
    assert report.start_html({"params": {"init_lookahead_m": np.zeros(0), "init_start": np.array(-1)}}) == ""
    assert report.start_html({"params": {}}) == "" and report.start_html({}) == ""


def test_heading_warning_only_when_front_and_back_fit_alike():
    def page(margin):
        return report.heading_html({"params": {"heading_margin": np.array(margin)}})

    assert "class='warn'" in page(1.004) and "fits 0.4 % worse" in page(1.004) and "markers.json" in page(1.004)
    assert "class='warn'" in page(0.83) and "fits 17.0 % better" in page(0.83)
    clear = page(1.6)
    assert "class='warn'" not in clear and "fits 60.0 % worse" in clear
    assert page(float("nan")) == "" and report.heading_html({"params": {}}) == "" and report.heading_html({}) == ""
    # the threshold is the tracker's
    below, above = report.HEADING_WARN_MARGIN - 1e-3, report.HEADING_WARN_MARGIN + 1e-3
    assert "class='warn'" in page(below) and "class='warn'" not in page(above)


def test_the_tracked_stature_is_shown_when_params_has_it():
    text = report.stature_html({"params": {"stature_m": np.array(1.8734)}})
    assert "1.87 m from the soles to the crown" in text and "frame 0's, held" in text
    varying = report.stature_html({"params": {"stature_m": np.array(1.8734), "frame_betas": np.zeros((3, 10))}})
    assert "changes over the sequence" in varying
    assert report.stature_html({"params": {}}) == "" and report.stature_html({}) == ""
    assert report.stature_html({"params": {"stature_m": np.array(np.nan)}}) == ""


def test_the_heading_warning_says_which_way_was_kept_and_the_other_setting():
    from scipy.spatial.transform import Rotation

    from stages.track.init import R_CAM_FROM_MODEL_AWAY, R_CAM_FROM_MODEL_FACING
    for R, kept, other in ((R_CAM_FROM_MODEL_FACING, "facing the camera", "away"),
                           (R_CAM_FROM_MODEL_AWAY, "its back to the camera", "facing")):
        turn = Rotation.from_euler("y", 20, degrees=True).as_matrix()  # not exactly square to the camera
        poses = np.zeros((2, 72))
        poses[0, :3] = Rotation.from_matrix(R @ turn).as_rotvec()
        text = report.heading_html({"params": {"heading_margin": np.array(1.01), "poses": poses}})
        assert f"kept {kept}; turned the other way round" in text and f"init_heading={other}</code>" in text
    # side-on (another heading won, its mirror image the other way round fitted about as well):
    # facing or away would be the wrong word, and init_heading cannot say it
    poses = np.zeros((2, 72))
    poses[0, :3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING @ Rotation.from_euler("y", 80, degrees=True)
                                        .as_matrix()).as_rotvec()
    text = report.heading_html({"params": {"heading_margin": np.array(1.01), "poses": poses}})
    assert "kept side-on to the camera; turned the other way round" in text and "init_heading=" not in text
    assert "a markers.json for frame 0 settles it" in text


def test_passes_line_says_which_passes_made_the_motion():
    one = report.passes_html({"params": {"backward_weight": np.full(5, np.nan)}})
    assert "one pass, forward in time" in one and "track_back.enabled" in one
    two = report.passes_html({"params": {"backward_weight": np.array([1.0, 0.9, 0.8])}})
    assert "forward and backward passes, fused" in two and "1.00 at the first frame, 0.80 at the last" in two
    three = report.passes_html({"params": {"backward_weight": np.full(3, 0.5), "passes": np.array(3)}})
    assert "three passes" in three and "the backward pass&#x27;s weight 0.50" in three
    assert "forward pass alone" not in three
    windowed = report.passes_html({"params": {"backward_weight": np.r_[np.full(3, 0.5), np.full(2, np.nan)],
                                              "passes": np.array(3)}})
    assert "three passes" in windowed and "after the first 3 frames" in windowed and "forward pass alone" in windowed
    tiled = report.passes_html({"params": {"backward_weight": np.r_[0.5, 0.5, 1.0, 0.0, 0.25, 0.5, 0.0, 0.5],
                                           "passes": np.array(3)}})
    assert "after the first 3 frames" in tiled and "restarted from its fit every 3 frames" in tiled
    assert "forward pass alone" not in tiled
    # a gated frame (weight 0 or 1) is not a tile's start, and the line names the gated frames
    gated = report.passes_html({"params": {"backward_weight": np.r_[0.5, 0.25, 0.0, 0.0, 0.25, 0.5],
                                           "pass_gated": np.r_[False, False, True, True, False, False],
                                           "passes": np.array(3)}})
    assert "restarted" not in gated and "the free-space gate" in gated and "2 frames (2-3)" in gated
    at_first = report.passes_html({"params": {"backward_weight": np.r_[1.0, 1.0, 0.75, 0.5, 0.5, 0.5],
                                              "passes": np.array(3), "pass_gated": np.r_[True, True, False, False,
                                                                                         False, False]}})
    assert "weight 0.50" in at_first  # a gated frame 0 (and its ramp) is not the planned weight
    assert "the free-space gate" not in tiled
    two_w = report.passes_html({"params": {"backward_weight": np.r_[1.0, 0.9, np.nan]}})
    assert "1.00 at the first frame, 0.90 at the last; after the first 2 frames" in two_w
    assert report.passes_html({"params": {}}) == "" and report.passes_html({}) == ""


def test_spread_lists_the_frames_where_the_fused_passes_disagree():
    w = report.SPREAD_WARN_M
    d = np.r_[0.01, w + 0.01, w + 0.02, 0.02, w + 0.005, np.nan]
    page = report.spread_html({"params": {"pass_spread_m": d}})
    assert "class='warn'" in page and "at 3 of 5 frames (1-2, 4)" in page
    assert page.count("<svg") == 1 and page.count("class=\"series\"") >= 1
    assert ">warn: 40 mm</text>" in page and 'stroke-dasharray="5 4"' in page  # the threshold drawn
    assert "free-space gate" not in page
    gated = report.spread_html({"params": {"pass_spread_m": d, "pass_gated": np.r_[False, True, True, False, False,
                                                                                     False]}})
    assert ">one pass alone<" in gated and "at 2 of them the fused body lay in space" in gated
    assert gated.count('class="series"') > page.count('class="series"')  # the gated frames drawn over the spread
    calm = report.spread_html({"params": {"pass_spread_m": np.r_[0.01, 0.012, np.nan]}})
    assert "class='warn'" not in calm and "within 40 mm" in calm and "largest 12.0 mm" in calm
    one = report.spread_html({"params": {"pass_spread_m": np.r_[w + 0.01]}})
    assert "<svg" not in one and "at 1 of 1 frames (0)" in one  # no plot of a single point
    # one pass, or an older run without the key: nothing to say
    assert report.spread_html({"params": {"pass_spread_m": np.full(4, np.nan)}}) == ""
    assert report.spread_html({"params": {}}) == "" and report.spread_html({}) == ""


def test_gated_frames_reads_pass_gated_and_ignores_a_misshapen_one():
    """params.npz's ``pass_gated`` as the report reads it: one flag per frame; an older run
    without it, or an array not one per frame (another tool's file), gates nothing rather
    than marking the wrong frames."""
    got = report._gated_frames({"pass_gated": np.r_[0, 1, 1, 0]}, 4)
    assert got.dtype == bool and got.tolist() == [False, True, True, False]
    assert report._gated_frames({"pass_gated": np.r_[[[False, True]], [[True, False]]]}, 4).tolist() == [
        False, True, True, False]  # (2, 2): one flag per frame once flattened
    for odd in (np.r_[True, True, True], np.ones(5, bool), np.array(True)):
        assert not report._gated_frames({"pass_gated": odd}, 4).any()
    assert report._gated_frames({}, 3).tolist() == [False] * 3
    page = report.spread_html({"params": {"pass_spread_m": np.r_[0.01, 0.05, 0.06, 0.01],
                                          "pass_gated": np.ones(7, bool)}})
    assert "one pass alone" not in page and "at 2 of 4 frames (1-2)" in page


def test_free_space_lists_the_frames_where_the_depth_contradicts_the_body():
    w = report.FREE_SPACE_WARN

    def export(body, cmesh=None):
        pf = {"body": {"free_space_share": body}}
        if cmesh is not None:
            pf["cmesh"] = {"free_space_share": cmesh}
        return {"fit": {"frames": len(body), "free_space_tol_m": 0.03, "body": {}, "per_frame": pf}}

    page = report.free_space_html(export([0.0, w + 0.1, w + 0.01, 0.001, None, w * 2], [0.0] * 6))
    assert "class='warn'" in page and f"at 3 of 5 frames (1-2, 5; worst {100 * (w + 0.1):.1f} % at frame 1)" in page
    assert "more than 30 mm in front" in page
    assert page.count("<svg") == 1 and f">warn: {100 * w:.0f} %</text>" in page
    calm = report.free_space_html(export([0.0, 0.004, w]))  # at the threshold is not over it
    assert "class='warn'" not in calm and "agrees with the depth" in calm and f"at most {100 * w:.1f} % " in calm
    assert "at 1 of 1 frames (0;" in report.free_space_html(export([0.5]))
    assert "<svg" not in report.free_space_html(export([0.5]))  # no plot of a single point
    assert "no frame's body projects into the image" in report.free_space_html(export([None, None]))
    # an older run's fit.json, metrics.json alone, or nothing: nothing to say
    assert report.free_space_html({"fit": {"body": {}, "per_frame": {"body": {}}}}) == ""
    assert report.free_space_html({}) == ""


def test_fit_json_is_read_beside_metrics_json(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps({"frames": 1, "body": {"hausdorff_m": {}}, "per_frame": {}}))
    (d / "fit.json").write_text(json.dumps({"frames": 1, "body": {}, "per_frame": {"body": {"free_space_share": [0.5]}}}))
    e = report.load_export(d)
    assert "hausdorff_m" in e["metrics"]["body"] and e["fit"]["per_frame"]["body"]["free_space_share"] == [0.5]
    (d / "metrics.json").unlink()  # without ground truth the fit figures stand for the metrics
    assert report.load_export(d)["metrics"] == report.load_export(d)["fit"]
    (d / "fit.json").write_text("[1, 2]")
    e = report.load_export(d)
    assert e["fit"] is None and e["metrics"] is None and e["problems"] == ["fit.json: not a fit.json layout (got list)"]


@pytest.mark.parametrize("fit", [
    {"frames": 2, "body": {}, "per_frame": {"body": {"free_space_share": ["oops", {}]}}},
    {"frames": 2, "body": {"free_space_share_max": "x", "cloud_distance_m": {"50": "a", "75": [1], "95": None}},
     "per_frame": {"body": {"free_space_share": [0.5, True]}, "cmesh": {"free_space_share": 3}}},
    {"frames": 2, "body": {}, "per_frame": {"body": [1, 2]}},
    {"frames": 2, "body": [], "per_frame": {}},
    {"frames": 2, "body": {}, "per_frame": [], "free_space_tol_m": float("nan")},
])
def test_a_malformed_fit_json_does_not_cost_the_page(tmp_path, fit):
    """A readable fit.json in another layout (hand-edited, another tool's, another version):
    the page is written, the other sequence's section is whole, and the file's own figures
    show as missing or the problem is named."""
    for name in ("bad", "good"):
        (tmp_path / name).mkdir()
    (tmp_path / "bad" / "fit.json").write_text(json.dumps(fit))
    cd = {"50": 0.01, "75": 0.02, "95": 0.03}
    good = {"frames": 2, "free_space_tol_m": 0.03,
            "body": {"fit_residual_m": 0.01, "cloud_distance_m": cd, "free_space_share": 0.25,
                     "free_space_share_max": 0.5},
            "per_frame": {"body": {"fit_residual_m": [0.01, 0.01], "cloud_distance_m": {k: [v, v] for k, v in cd.items()},
                                   "free_space_share": [0.0, 0.5]}}}
    (tmp_path / "good" / "fit.json").write_text(json.dumps(good))
    summary = {"pipeline": "p", "started": "x", "finished": "y", "sequences": ["bad", "good"],
               "failed_sequences": [], "steps": []}
    page = report.write_report(summary, tmp_path).read_text(encoding="utf-8")
    assert "the depth contradicts the tracked body at 1 of 2 frames (1;" in page  # the good sequence's section
    assert "<h2>bad</h2>" in page or "<h2>bad " in page
    assert "inf %" not in page and "nan mm" not in page


def test_member_names_in_the_status_note_are_escaped():
    summary = {"steps": [], "inputs": {}}
    html_ = report.status_table(summary, ["ok1"], [], {}, {"ok1": [("ann", ["<img src=x onerror=alert(1)>"])]})
    assert "<img" not in html_ and "&lt;img src=x onerror=alert(1)&gt;" in html_
