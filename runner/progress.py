"""Live progress per sequence and stage: a rich table on a terminal, log lines otherwise."""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import defaultdict
from typing import Any

from runner.plan import CACHED, DONE, FAILED, SKIPPED, WOULD_RUN, Step

log = logging.getLogger("runner")
FINAL = (DONE, CACHED, FAILED, SKIPPED, WOULD_RUN)


def _row(step: Step) -> str:
    if step.seq is not None:
        return step.seq
    return f"group {step.group}" if step.group is not None else "(global)"


class Progress:
    """Counts per (row, node); ``live`` renders a rich table, else plain log lines.

    Use as a context manager; pass :meth:`new` and :meth:`change` to the scheduler.
    """

    def __init__(self, live: bool | None = None, heartbeat_s: float = 10.0):
        self.live = sys.stderr.isatty() if live is None else live
        self.total: dict[tuple[str, str], int] = defaultdict(int)
        self.counts: dict[tuple[str, str], dict[str, int]] = defaultdict(lambda: defaultdict(int))
        self.nodes: list[str] = []
        self.resolved: dict[tuple[str, str], int] = defaultdict(int)
        self.finished = 0
        self.heartbeat_s = heartbeat_s
        self._live: Any = None
        self._stop = threading.Event()
        self._beat: threading.Thread | None = None

    def __enter__(self) -> "Progress":
        if self.live:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(self._table(), console=Console(stderr=True), refresh_per_second=4,
                              get_renderable=self._table, transient=False)
            self._live.__enter__()
        elif self.heartbeat_s > 0:  # a log line every heartbeat_s, also while one long step runs
            self._beat = threading.Thread(target=self._heartbeat, daemon=True, name="progress-heartbeat")
            self._beat.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        if self._beat is not None:
            self._beat.join(timeout=1.0)
            self._beat = None
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def _heartbeat(self) -> None:
        start = time.monotonic()
        while not self._stop.wait(self.heartbeat_s):
            log.info("progress: %d of %d steps resolved, %.0f s in", self.finished, sum(self.total.values()),
                     time.monotonic() - start)

    def new(self, steps: list[Step]) -> None:
        for s in steps:
            k = (_row(s), s.node)
            self.total[k] += 1
            if s.node not in self.nodes:
                self.nodes.append(s.node)

    def change(self, step: Step) -> None:
        if step.status not in FINAL:
            return
        k = (_row(step), step.node)
        c = self.counts[k]
        c[step.status] += 1
        self.finished += 1
        if step.status == FAILED:
            log.error("FAILED %s: %s", step.label(), step.error)
        if self._live is not None:
            return
        self.resolved[k] += 1
        if self.resolved[k] == self.total[k]:
            parts = ", ".join(f"{v} {n}" for n, v in sorted(c.items()) if v)
            log.info("%s / %s: %s", k[0], k[1], parts)

    def _table(self) -> Any:
        from rich.table import Table

        table = Table(title="runner", expand=False)
        table.add_column("sequence")
        for n in self.nodes:
            table.add_column(n, justify="right")
        rows = sorted({r for r, _ in self.total})
        for r in rows:
            cells = []
            for n in self.nodes:
                tot = self.total.get((r, n), 0)
                if not tot:
                    cells.append("")
                    continue
                c = self.counts.get((r, n), {})
                ok = c.get(DONE, 0) + c.get(CACHED, 0)
                bad = c.get(FAILED, 0) + c.get(SKIPPED, 0)
                cell = f"{ok}/{tot}"
                if bad:
                    cell += f" [red]{bad} failed/skipped[/red]"
                elif ok == tot:
                    cell = f"[green]{cell}[/green]"
                cells.append(cell)
            table.add_row(r, *cells)
        return table
