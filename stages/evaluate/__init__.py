"""Evaluation, exports and the report (issue 7): metrics, params.npz, track.mcap, renders, report.html."""
