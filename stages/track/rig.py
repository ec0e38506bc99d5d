"""The parts of the body model that the chain's step uses besides the model itself, made once.

Every step of the tracking chain (``track``, ``track_back``) fits the body through a coarse
sub-body (the fine NRICP's template, :func:`stages.track.bodyfit.make_sub_body`) and a fixed
set of IK markers (:func:`stages.track.ik.select_markers`). Both depend only on the body
model and two of the chain's parameters, yet they cost about 17 ms to make (a decimation
and a farthest-point sampling), which every step paid again: 2 x 17 ms per frame over the
two passes. The ``rig`` stage makes them once per body model (scope global) and the
chain's steps read them; a plain call without a rig makes its own, the same.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from runner.types import Output, StageDef
from stages.body.model import BodyModel
from stages.track.bodyfit import SubBody, make_sub_body
from stages.track.ik import select_markers


@dataclass(frozen=True)
class RigParams:
    """The chain's parameters the rig is made for (pipeline.yaml gives the ``rig`` stage
    ``params_from: track``, so that they are the chain's own): ``sub_body_vertices`` (the
    sub-body's size, about) and ``markers_per_bone``."""

    sub_body_vertices: int = 1500
    markers_per_bone: int = 8

    def __post_init__(self) -> None:
        if self.sub_body_vertices < 4:
            raise ValueError(f"sub_body_vertices must be >= 4, got {self.sub_body_vertices}")
        if self.markers_per_bone < 1:
            raise ValueError(f"markers_per_bone must be >= 1, got {self.markers_per_bone}")


def model_key(model: BodyModel) -> np.ndarray:
    """(16,) uint8: a digest of what a rig is made from, the model's template vertices,
    faces and skinning weights (their exact bytes)."""
    h = hashlib.blake2b(digest_size=16)
    for a in (model.v_template, model.faces, model.weights):
        h.update(np.ascontiguousarray(a).tobytes())
    return np.frombuffer(h.digest(), np.uint8).copy()


@dataclass(frozen=True)
class Rig:
    """sub : SubBody (ids (K,) int64 body vertex ids, faces (G, 3) int32 over 0..K-1);
    markers : (M,) int64 body vertex ids, grouped by joint; params : what it was made for;
    n_verts : the body model's vertex count; model : :func:`model_key` of that model."""

    sub: SubBody
    markers: np.ndarray
    params: RigParams
    n_verts: int
    model: np.ndarray

    def fits(self, model: BodyModel, sub_body_vertices: int, markers_per_bone: int) -> bool:
        """Whether this rig is the one :func:`make_rig` would make for ``model`` with these
        parameters (the same model, by :func:`model_key`; the same parameters)."""
        return (self.n_verts == model.n_verts and self.params.sub_body_vertices == sub_body_vertices
                and self.params.markers_per_bone == markers_per_bone
                and np.array_equal(self.model, model_key(model)))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ``rig`` artifact: sub_ids, sub_faces, markers, and the parameters and size it fits."""
        return {"sub_ids": np.asarray(self.sub.ids, np.int64), "sub_faces": np.asarray(self.sub.faces, np.int32),
                "markers": np.asarray(self.markers, np.int64),
                "sub_body_vertices": np.asarray(self.params.sub_body_vertices, np.int64),
                "markers_per_bone": np.asarray(self.params.markers_per_bone, np.int64),
                "n_verts": np.asarray(self.n_verts, np.int64), "model": np.asarray(self.model, np.uint8)}

    @classmethod
    def from_arrays(cls, arrays: dict) -> "Rig":
        """Read :meth:`to_arrays`' dict back (an artifact of the ``rig`` stage)."""
        missing = sorted({"sub_ids", "sub_faces", "markers", "sub_body_vertices", "markers_per_bone", "n_verts",
                          "model"} - set(arrays))
        if missing:
            raise ValueError(f"a rig needs {missing}; got keys {sorted(arrays)}")
        n = int(np.asarray(arrays["n_verts"]))
        sub_ids = np.asarray(arrays["sub_ids"], np.int64)
        faces = np.asarray(arrays["sub_faces"], np.int32).reshape(-1, 3)
        markers = np.asarray(arrays["markers"], np.int64)
        for name, ids, bound in (("sub_ids", sub_ids, n), ("markers", markers, n), ("sub_faces", faces, len(sub_ids))):
            if ids.size and (ids.min() < 0 or ids.max() >= bound):
                raise ValueError(f"rig {name} out of range [0, {bound})")
        params = RigParams(int(np.asarray(arrays["sub_body_vertices"])), int(np.asarray(arrays["markers_per_bone"])))
        return cls(SubBody(ids=sub_ids, faces=faces), markers, params, n, np.asarray(arrays["model"], np.uint8))


def make_rig(model: BodyModel, params: RigParams = RigParams()) -> Rig:
    """The sub-body and the IK markers of ``model`` (see the module's docstring)."""
    return Rig(make_sub_body(model, params.sub_body_vertices), select_markers(model, params.markers_per_bone),
               params, model.n_verts, model_key(model))


def rig_for(model: BodyModel, sub_body_vertices: int, markers_per_bone: int, rig: Rig | None = None) -> Rig:
    """``rig`` when it fits ``model`` and these parameters (:meth:`Rig.fits`), else a new one."""
    if rig is not None and rig.fits(model, sub_body_vertices, markers_per_bone):
        return rig
    return make_rig(model, RigParams(sub_body_vertices, markers_per_bone))


def run(params: RigParams, *, model: dict) -> dict:
    """Runner entry point (scope global): the body model's rig, as arrays."""
    return {"rig": make_rig(BodyModel.from_arrays(model), params).to_arrays()}


STAGE = StageDef(
    name="rig",
    fn=run,
    scope="global",
    inputs=("model",),
    outputs={"rig": Output("arrays")},
    params=RigParams,
    libraries=("numpy", "scipy", "fast-simplification", "pykdtree"),
    doc="the body model's NRICP sub-body and IK markers, made once for the tracking chain's steps",
)
