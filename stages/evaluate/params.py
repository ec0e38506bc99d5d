"""The ``export_params`` stage: the AMASS-style ``params.npz`` of ``specs/outputs.md``.

Keys of outputs.md: ``poses`` (T, 72), ``betas`` (10,), ``trans`` (T, 3), ``joints``
(T, 24, 3), ``mocap_framerate`` (), ``model`` () (``"name:hash"``). Extra keys, which
SMPL tooling ignores as it ignores AMASS's ``gender`` or ``dmpls``: ``flagged`` (T,) bool
and ``residual_m`` (T,) float64 (the tracker's per-frame state), ``heading_margin`` ()
float64 (frame 0's automatic start: the other told heading's residual over the chosen
one's, near 1 when front and back were hard to tell apart; NaN with markers.json),
``leftover_px`` (T,) int64 (the segmentation leftovers' pixels triangulate dropped), ``stature_m``
() float64 (the tracked shape's height, soles to crown in the rest pose, metres), and, only when the
tracker changed the shape coefficients during the sequence, ``frame_betas`` (T, 10)
(``betas`` is then frame 0's; repose frame t with ``frame_betas[t]`` to reproduce it).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from runner.types import Output, StageDef
from stages.body.model import BodyModel

N_JOINTS = 24


@dataclass(frozen=True)
class ExportParamsParams:
    """model_name: the body model's name in ``model`` when the model arrays carry no ``name`` entry."""

    model_name: str = "body_model"


def model_digest(model: Mapping[str, np.ndarray]) -> str:
    """Content hash of a body model's arrays: blake2b-128 hex over sorted keys, dtype, shape and bytes.

    Parameters
    ----------
    model : {name: np.ndarray}, the SMPL-layout arrays (any keys)

    Returns
    -------
    32 hex characters; equal arrays give equal digests, whatever the dict order
    """
    h = hashlib.blake2b(digest_size=16)
    for key in sorted(model):
        a = np.asarray(model[key])
        if a.dtype == object:
            raise ValueError(f"model array {key!r} has object dtype; only plain arrays can be hashed")
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def model_tag(model: Mapping[str, np.ndarray], default_name: str) -> str:
    """``"name:hash"``: the model's own ``name`` entry (0-d string) if any, else ``default_name``."""
    name = str(np.asarray(model["name"])) if "name" in model else default_name
    return f"{name}:{model_digest(model)}"


def _field(state: Sequence[Mapping[str, np.ndarray]], key: str, shape: tuple[int, ...]) -> np.ndarray:
    out = np.zeros((len(state), *shape), np.float64)
    for t, s in enumerate(state):
        if key not in s:
            raise ValueError(f"state[{t}] has no {key!r}; keys are {sorted(s)}")
        a = np.asarray(s[key], np.float64)
        if a.shape != shape:
            raise ValueError(f"state[{t}][{key!r}] must be {shape}, got {a.shape}")
        out[t] = a
    return out


def params_arrays(state: Sequence[Mapping[str, np.ndarray]], fps: float, tag: str) -> dict[str, np.ndarray]:
    """Stack the per-frame tracker states into params.npz's arrays.

    Parameters
    ----------
    state : T dicts {"pose": (72,) rad axis-angle, "betas": (10,), "trans": (3,) m,
        "joints": (24, 3) m camera frame, "flagged": bool 0-d, "residual_m": 0-d m}
    fps : float, frames per second of the input
    tag : the ``model`` string, ``"name:hash"``

    Returns
    -------
    {"poses": (T, 72) float64, "betas": (10,) float64, "trans": (T, 3) float64,
     "joints": (T, 24, 3) float64, "mocap_framerate": () float64, "model": () str,
     "flagged": (T,) bool, "residual_m": (T,) float64, "heading_margin": () float64,
     "leftover_px": (T,) int64 (the segmentation leftovers triangulate dropped; 0 when the
     state does not say), "init_lookahead_m": (C,) float64 (an automatic frame 0 judged by
     the frames after it: each candidate's mean residual over them, metres; (0,) otherwise),
     "init_lookahead_from": (C,) int64 (the start each candidate was fitted from),
     "init_lookahead_kind": (C,) int64 (0 the start's fit, 1 its other told heading, 2 its
     limb runner-up), "init_start": () int64 (the kept candidate; -1 without),
     "backward_weight": (T,) float64 (the backward tracking pass's weight in the fused
     motion, ``smooth``; NaN without a backward pass and after its window, where the forward
     pass alone made the frame), "pass_spread_m": (T,) float64 (how far apart the two
     fused passes held the body, metres, RMS over its vertices, ``smooth``; NaN where one
     pass alone made the frame), "pass_gated": (T,) bool (the free-space gate took one pass
     alone there, ``smooth``; its ``backward_weight`` is then 0 or 1), "passes": () int64 (how many tracking
     passes ran: 1 forward, 2 and backward, 3 and forward again; 0 when the state does not say),
     ["frame_betas": (T, 10) float64]}
    """
    if len(state) == 0:
        raise ValueError("export_params: state has 0 frames")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"export_params: fps must be positive, got {fps!r}")
    betas = _field(state, "betas", (10,))
    out = {
        "poses": _field(state, "pose", (3 * N_JOINTS,)),
        "betas": betas[0].copy(),
        "trans": _field(state, "trans", (3,)),
        "joints": _field(state, "joints", (N_JOINTS, 3)),
        "mocap_framerate": np.array(float(fps), np.float64),
        "model": np.array(tag),
        "flagged": np.array([bool(np.asarray(s.get("flagged", False))) for s in state], bool),
        "residual_m": np.array([float(np.asarray(s.get("residual_m", np.nan))) for s in state], np.float64),
        "heading_margin": np.array(float(np.asarray(state[0].get("heading_margin", np.nan))), np.float64),
        "leftover_px": np.array([int(np.asarray(s.get("leftover_px", 0))) for s in state], np.int64),
        "init_lookahead_m": np.asarray(state[0].get("init_lookahead_m", np.zeros(0)), np.float64).reshape(-1),
        "init_lookahead_from": np.asarray(state[0].get("init_lookahead_from", np.zeros(0)), np.int64).reshape(-1),
        "init_lookahead_kind": np.asarray(state[0].get("init_lookahead_kind", np.zeros(0)), np.int64).reshape(-1),
        "init_start": np.array(int(np.asarray(state[0].get("init_start", -1))), np.int64),
        "backward_weight": np.array([float(np.asarray(s.get("backward_weight", np.nan))) for s in state], np.float64),
        "pass_spread_m": np.array([float(np.asarray(s.get("pass_spread_m", np.nan))) for s in state], np.float64),
        "pass_gated": np.array([bool(np.asarray(s.get("gated", False))) for s in state], bool),
        "passes": np.array(int(np.asarray(state[0].get("passes", 0))), np.int64),
    }
    if not np.array_equal(betas, np.broadcast_to(betas[0], betas.shape)):
        out["frame_betas"] = betas
    return out


def run(params: ExportParamsParams, *, state: list[dict], meta: dict, model: dict) -> dict:
    """Runner entry point (sequence scope): ``{"params": params.npz arrays}``, with
    ``stature_m`` () float64, ``betas``' height in the rest pose (metres, soles to crown)."""
    if "fps" not in meta:
        raise ValueError(f"export_params: meta has no 'fps'; keys are {sorted(meta)}")
    arrays = params_arrays(state, float(meta["fps"]), model_tag(model, params.model_name))
    arrays["stature_m"] = np.array(BodyModel.from_arrays(model).stature_m(arrays["betas"]), np.float64)
    return {"params": arrays}


STAGE = StageDef(name="export_params", fn=run, scope="sequence", inputs=("state", "meta", "model"),
                 outputs={"params": Output("npz")}, params=ExportParamsParams, libraries=("numpy",),
                 doc="AMASS-style params.npz (outputs.md)")
