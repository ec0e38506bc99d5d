"""The contract between the generic runner and the project's stages.

Nothing here knows about bodies. A stage is a plain function plus a ``StageDef`` that
tells the runner its scope, its input ports, its output ports (with their artifact
kind) and its parameter dataclass. The wiring of ports between stages lives in
``pipeline.yaml``; the runner checks it against these declarations.

Stage function signature
------------------------
::

    def run(params: MyParams, *, port_a, port_b, ...) -> dict[str, value]

- ``params`` is an instance of ``StageDef.params`` (a frozen dataclass), filled from
  pipeline.yaml over the dataclass defaults.
- Every declared input port arrives as a keyword. Context keywords ``sequence``
  (str, the sequence name), ``frame`` (int, the frame number) and ``group`` (str, the
  group key) are passed when the function declares them; they then enter the step key.
- The result is a dict with exactly the declared output port names. An output declared
  ``optional=True`` may be ``None`` (nothing is stored, downstream receives ``None``).

Values by kind (what a stage receives and returns)
--------------------------------------------------
- ``mesh``   : :class:`Mesh` <-> binary PLY
- ``arrays`` : ``dict[str, np.ndarray]`` (no object dtype; scalars as 0-d arrays,
  strings as 0-d unicode arrays) <-> MCAP
- ``json``   : JSON-able ``dict`` <-> MCAP (one JSON message)
- ``npz``    : ``dict[str, np.ndarray]`` <-> ``.npz`` (read with ``allow_pickle=False``);
  for files that users point other tools at (a body-model file, params.npz)
- ``file``   : ``bytes`` <-> a file with extension ``Output.ext`` (``.mcap``, ``.html``,
  ``.png``): for artifacts in someone else's format, written as they are

Scopes and how values cross them
--------------------------------
- ``global``   one step per run (e.g. building the default body model)
- ``sequence`` one step per sequence
- ``group``    one step per group of sequences sharing a key (``group_by`` in
  pipeline.yaml names a field of a sequence-scope json output, e.g. the subject)
- ``frame``    one step per frame of a sequence, independent of each other
- ``chain``    one step per frame, in order: an input wired as ``stage.port@prev``
  receives that port's value at the previous frame (``None`` at the first frame)

From a coarser scope to a finer one a value is broadcast (a frame step sees its
sequence's value, its group's value, the global value). From a finer scope to a
coarser one it is gathered: frames to their sequence as a ``list`` in frame order;
sequences to their group or to global as a ``dict`` {sequence name: value} (frame
values: {sequence name: list}).

A sequence-scope output declared ``fanout=True`` is a ``list`` with one value per frame;
each element is stored as its own artifact, and frame/chain steps downstream receive
their own frame's element. The sequence's frame count is the length of the source
stage's fanout output named in pipeline.yaml.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping

import numpy as np

Scope = Literal["global", "sequence", "group", "frame", "chain"]
Kind = Literal["mesh", "arrays", "json", "npz", "file"]

SCOPES: tuple[str, ...] = ("global", "sequence", "group", "frame", "chain")
KINDS: tuple[str, ...] = ("mesh", "arrays", "json", "npz", "file")


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh as stages exchange it (and as PLY stores it).

    Parameters
    ----------
    vertices : (N, 3) float64 or float32, metres, camera frame unless a stage says otherwise
    faces : (F, 3) int32, 0-based vertex indices (may be empty: a point set)
    vertex_normals : (N, 3) float32, unit, optional
    vertex_colors : (N, 3) uint8, optional
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh.vertices must be (N, 3), got {v.shape}")
        if f.size == 0:
            f = np.zeros((0, 3), np.int32)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"Mesh.faces must be (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"Mesh.faces index out of range [0, {len(v)}): min {f.min()}, max {f.max()}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int32, copy=False))
        for name in ("vertex_normals", "vertex_colors"):
            a = getattr(self, name)
            if a is not None:
                a = np.asarray(a)
                if a.shape != v.shape:
                    raise ValueError(f"Mesh.{name} must be {v.shape}, got {a.shape}")
                object.__setattr__(self, name, a)


@dataclass(frozen=True)
class Output:
    """An output port: its artifact kind, and whether it fans out per frame."""

    kind: Kind
    fanout: bool = False
    optional: bool = False
    ext: str = ""  # for kind "file": the file extension, e.g. ".mcap"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown artifact kind {self.kind!r}; expected one of {KINDS}")
        if self.kind == "file" and not self.ext.startswith("."):
            raise ValueError(f"a 'file' output needs ext like '.mcap', got {self.ext!r}")


@dataclass(frozen=True)
class NoParams:
    """For stages without parameters."""


@dataclass(frozen=True)
class StageDef:
    """A stage as the runner sees it.

    ``fn`` must be a module-level function (worker processes import it by reference).
    ``version`` is bumped by hand when results change for a reason the code hash cannot
    see. ``libraries`` are the distributions whose installed versions enter the step key.
    ``segment`` (chain stages only): a function of a node's params giving the length, in
    frames, of the segments its chain restarts at (0 or None: one chain over the slice).
    Every ``@prev`` and ``@next`` wire of such a node then reads None across each segment
    boundary (counted from the slice's first frame), as at the slice's own ends, so a
    segment's steps wait on no other segment's and segments run in parallel. The stage
    must start its chain there as it does at the slice's ends.
    """

    name: str
    fn: Callable[..., Mapping[str, Any]]
    scope: Scope
    inputs: tuple[str, ...]
    outputs: Mapping[str, Output]
    params: type = NoParams
    version: str = "1"
    libraries: tuple[str, ...] = ("numpy",)
    doc: str = ""
    segment: Callable[[Any], int] | None = None

    def __post_init__(self) -> None:
        if self.scope not in SCOPES:
            raise ValueError(f"stage {self.name!r}: unknown scope {self.scope!r}; expected one of {SCOPES}")
        if self.segment is not None and self.scope != "chain":
            raise ValueError(f"stage {self.name!r}: only a chain stage has segments, not a {self.scope} stage")
        if not dataclasses.is_dataclass(self.params):
            raise ValueError(f"stage {self.name!r}: params must be a dataclass type, got {self.params!r}")


@dataclass(frozen=True)
class Registry:
    """The stages a project offers. pipeline.yaml can name only these.

    ``finalizers`` are called after a run with the run summary and the output folder
    (e.g. to write an HTML report over everything exported). ``finalizer_outputs``: the
    files they write, relative to the output folder; the runner removes them, with
    ``run.json``, before an export replaces anything, so that a folder left by an
    interrupted export holds no summary or report of an earlier run beside the mix.
    """

    stages: Mapping[str, StageDef]
    finalizers: tuple[Callable[..., None], ...] = field(default=())
    finalizer_outputs: tuple[str, ...] = field(default=())

    @classmethod
    def of(cls, *stages: StageDef, finalizers: tuple[Callable[..., None], ...] = (),
           finalizer_outputs: tuple[str, ...] = ()) -> "Registry":
        names = [s.name for s in stages]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"stage names registered twice: {dup}")
        return cls(stages={s.name: s for s in stages}, finalizers=finalizers, finalizer_outputs=finalizer_outputs)
