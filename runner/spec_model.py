"""The validated form of pipeline.yaml: frozen dataclasses (built by runner.spec)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

SOURCE = "source"
# keywords a stage function may take besides its inputs: its step's sequence name, frame
# number, group key, and (sequence and frame steps) the first frame of the sequence's slice
CONTEXT_KEYWORDS = ("sequence", "frame", "group", "first_frame")


class SpecError(Exception):
    """pipeline.yaml or the command line has problems; ``problems`` lists each one."""

    def __init__(self, problems: list[str]):
        super().__init__("\n".join(problems))
        self.problems = list(problems)


@dataclass(frozen=True)
class Wire:
    """An input's source: ``node.port``, ``node.port@prev`` (previous frame),
    ``node.port@next`` (next frame: a chain that reads its own ``@next`` runs backward in
    time) or ``node.port@head:K`` (``head`` K: at the slice's first frame, the list of the
    first K frames' values; None at the others)."""

    node: str
    port: str
    prev: bool = False
    head: int = 0
    next: bool = False

    def __str__(self) -> str:
        return f"{self.node}.{self.port}" + ("@prev" if self.prev else "@next" if self.next else
                                             f"@head:{self.head}" if self.head else "")

    @property
    def across_frames(self) -> bool:
        """The wire reads another frame's step (``@prev`` or ``@next``): not an edge of the node graph."""
        return self.prev or self.next


@dataclass(frozen=True)
class GroupBy:
    """``node.port.field``: the field of a sequence-scope json output that keys groups."""

    node: str
    port: str
    field: str

    def __str__(self) -> str:
        return f"{self.node}.{self.port}.{self.field}"


@dataclass(frozen=True)
class NodeSpec:
    """One entry of ``stages:`` (or the source): a registered stage, wired and parametrised."""

    name: str
    stage: str
    scope: str
    inputs: Mapping[str, Wire]
    params: Any
    group_by: GroupBy | None = None
    # group and global nodes: "all" (a member's failure skips the step) or "succeeded" (the
    # step runs over the members whose inputs resolved; runner.plan.Plan.drop_member)
    members: str = "all"


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence: an --input path through the source stage, or a generator stage."""

    name: str
    stage: str
    params: Any
    inputs: Mapping[str, Wire]
    path: Path | None = None


@dataclass(frozen=True)
class ExportSpec:
    """``pattern: node.port``; pattern fields among {sequence}, {frame}, {group}."""

    pattern: str
    node: str
    port: str
    fields: tuple[str, ...]


@dataclass(frozen=True)
class Pipeline:
    """A validated pipeline: nodes in topological order (the source first)."""

    path: Path
    root: Path
    nodes: Mapping[str, NodeSpec]
    order: tuple[str, ...]
    source_input: str
    frames_port: str
    sequences: tuple[SequenceSpec, ...]
    exports: tuple[ExportSpec, ...]
