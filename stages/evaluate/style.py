"""report.html's inline stylesheet and page script (no external fonts, CSS or scripts)."""

PAGE_CSS = """
body { font-family: sans-serif; margin: 24px auto; max-width: 1280px; color: #222; background: #fff; }
h1 { font-size: 22px; } h2 { font-size: 19px; border-bottom: 1px solid #ccc; padding-bottom: 4px; }
h3 { font-size: 15px; margin-top: 18px; }
table { border-collapse: collapse; margin: 8px 0; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th:first-child, td:first-child { text-align: left; }
tr.total td { font-weight: bold; }
.muted { color: #777; } .warn { color: #a15c00; }
.badge.failed { background: #c62828; color: #fff; border-radius: 3px; padding: 1px 6px; font-size: 13px; }
ul.errors pre { background: #fff3f3; border-left: 3px solid #c62828; padding: 6px; white-space: pre-wrap; }
img.render { max-width: 100%; max-height: 720px; border: 1px solid #ddd; }
.plots { display: flex; flex-wrap: wrap; gap: 12px; }
svg.plot { background: #fff; border: 1px solid #ddd; }
svg.plot .title { font-size: 12px; font-weight: bold; fill: #222; }
svg.plot .tick, svg.plot .legend { font-size: 11px; fill: #333; }
svg.plot .label { font-size: 12px; fill: #222; }
svg.plot .empty { font-size: 13px; fill: #999; }
svg.plot .frame { fill: none; stroke: #888; stroke-width: 1; }
svg.plot .grid { stroke: #e4e4e4; stroke-width: 1; }
section.sequence { margin-top: 28px; }
table.status td { text-align: left; } td.path { font-family: monospace; font-size: 12px; color: #555; }
"""

# Sets #report-status[data-ready] to "1" once every non-empty plot has drawn lines (non-zero
# SVG bounding boxes) and every image has decoded; else "error" and one console.error.
# data-plot-rects lists every non-empty plot's page rectangle "x,y,w,h" (CSS pixels), ";"-separated.
PAGE_SCRIPT = """
(function () {
  function check() {
    var status = document.getElementById('report-status');
    var problems = [], lines = 0, rects = [];
    var plots = document.querySelectorAll('svg.plot');
    plots.forEach(function (svg, i) {
      if (svg.querySelector('.empty')) { return; }
      var drawn = 0;
      svg.querySelectorAll('.series').forEach(function (s) {
        var b = s.getBBox();
        if (b.width > 0 || b.height > 0) { drawn += 1; }
      });
      if (drawn === 0) { problems.push('plot ' + i + ' drew no lines'); }
      lines += drawn;
      var r = svg.getBoundingClientRect();
      rects.push([r.left + window.scrollX, r.top + window.scrollY, r.width, r.height].map(Math.round).join(','));
    });
    document.querySelectorAll('img').forEach(function (img, i) {
      if (!img.complete || img.naturalWidth === 0) { problems.push('image ' + i + ' did not decode'); }
    });
    status.dataset.plots = String(plots.length);
    status.dataset.lines = String(lines);
    status.dataset.plotRects = rects.join(';');
    if (problems.length) {
      status.dataset.ready = 'error';
      console.error('report: ' + problems.join('; '));
      return;
    }
    status.dataset.ready = '1';
  }
  if (document.readyState === 'complete') { check(); } else { window.addEventListener('load', check); }
})();
"""
