"""Two tracking passes over one recording, forward and backward in time, fused (beyond the paper).

The chain (:mod:`stages.track.chain`) fits frame t starting from frame t-1, so where one
view says little (a nearly round torso turning fast, an arm half hidden) each fit stays
near where the previous frame left it: on the real dance, the tracked torso's turn lags
the true turn by 6-8 degrees (docs/tracking.md). Run backward in time, from the last
frame's forward fit, the chain lags the other way. This module fuses the two passes frame
by frame: each joint's rotation is the normalised weighted mean of the two unit
quaternions (the pair's signs aligned first), the root translation the weighted mean. For
rotations that differ by a few degrees this is the rotation half way between them (at
``weight`` 0.5). A frame one pass flagged as lost takes the other pass's fit. The shape
and every other key come from the forward pass, so frame 0's initialisation record
stays with it.

In pipeline.yaml the ``track_back`` node (stage ``track_back``, :func:`run_backward`) is
the backward pass: a chain reading its own ``@next``, so the runner runs it from the
slice's last frame to its first, after the forward ``track`` chain. It runs in journeys
of ``window_frames`` (60; 0: one over the whole slice), each starting from the forward
pass's fit at the last frame of its tile of the slice (docs/tracking.md, "The later
passes' window" and "A backward pass per tile"); the third pass covers the first tile, and
after it ``smooth`` fuses the backward pass with the forward one. Its move from the
next frame onto this one is ``align``'s forward alignment turned round
(:func:`inverted_alignment`), so its step is the chain's ``track_frame`` alone, about 0.35 s
CPU per frame. It is on by default (``--set track_back.enabled=false`` turns it off);
``smooth`` fuses the two (:func:`fuse_passes`, with :func:`pass_weights`) before it smooths.
``bench/track.py`` measures it (both passes by default; docs/tracking.md, "Forward and
backward", "Which pass, where" and "The backward pass turns the forward alignment round").

All geometry in the camera frame, metres; pose as SMPL axis-angle (72,) per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from runner.types import Mesh, Output, StageDef
from stages.body.model import BodyModel
from stages.body.names import N_JOINTS
from stages.track.bodyfit import nearest_within
from stages.track.chain import VISIBILITY_KEYS, TrackParams, track_frame
from stages.track.freespace import depth_view
from stages.track.rig import Rig


def fuse_passes(forward: list[dict], backward: list[dict], weight: float | np.ndarray = 0.5) -> list[dict]:
    """The two passes' states fused frame by frame.

    Parameters
    ----------
    forward, backward : T states each (``pose`` (72,), ``betas`` (10,), ``trans`` (3,),
        ``flagged`` ()), frame t of both the same frame in time (the backward pass already
        put back in time order)
    weight : the backward pass's weight in [0, 1] (0: the forward pass as it is), one for
        every frame or (T,) one per frame

    Returns
    -------
    T new states: the forward state's keys but ``joints``, left for the caller to recompute
    from the fused pose (as ``smooth`` does), with ``pose``, ``trans`` and ``flagged`` (lost
    in both passes) replaced; the inputs are not modified
    """
    if len(forward) != len(backward):
        raise ValueError(f"the passes differ in length: {len(forward)} forward, {len(backward)} backward frames")
    w = np.array(weight, np.float64)  # a copy: the lost frames' weights are set below
    if w.ndim == 0:
        w = np.full(len(forward), float(w))
    if w.shape != (len(forward),):
        raise ValueError(f"weight must be a number or one per frame ({len(forward)}), got shape {w.shape}")
    if not np.all((w >= 0.0) & (w <= 1.0)):
        raise ValueError(f"weight must be in [0, 1], got {weight}")
    if not forward:
        return []
    lost_f = np.array([bool(np.asarray(s["flagged"])) for s in forward])
    lost_b = np.array([bool(np.asarray(s["flagged"])) for s in backward])
    w[lost_f] = 1.0  # (T,) the backward pass's weight
    w[lost_b] = 0.0  # lost in both: the forward pass's, flagged
    t = len(forward)
    qf, qb = (Rotation.from_rotvec(np.stack([np.asarray(s["pose"], np.float64) for s in states]).reshape(-1, 3))
              .as_quat().reshape(t, N_JOINTS, 4) for states in (forward, backward))
    qb = np.where((np.einsum("tjc,tjc->tj", qf, qb) < 0)[..., None], -qb, qb)  # the same hemisphere
    q = (1.0 - w)[:, None, None] * qf + w[:, None, None] * qb
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    poses = Rotation.from_quat(q.reshape(-1, 4)).as_rotvec().reshape(t, 3 * N_JOINTS)
    trans = ((1.0 - w)[:, None] * np.stack([np.asarray(s["trans"], np.float64) for s in forward])
             + w[:, None] * np.stack([np.asarray(s["trans"], np.float64) for s in backward]))
    # joints and the visible vertex ids belong to the forward pass's pose, not the fused one
    return [{**{k: v for k, v in s.items() if k != "joints" and k not in VISIBILITY_KEYS},
             "pose": poses[i], "trans": trans[i],
             "flagged": np.asarray(bool(lost_f[i] and lost_b[i]))} for i, s in enumerate(forward)]


def pass_weights(n_frames: int, weight: float = 0.5, decay_frames: float = 30.0) -> np.ndarray:
    """The backward pass's weight per frame, for :func:`fuse_passes`: (T,) float64.

    The forward pass starts from frame 0's initialisation, and its first frames carry that
    fit's error until the chain recovers from it. The backward pass reaches those frames
    last, after the whole recording, and it never goes through frame 0's fit. So the early
    frames lean on the backward pass:

        w(t) = weight + (1 - weight) exp(-t / decay_frames),

    1 at frame 0 (the backward pass alone), half way back to ``weight`` by 0.7 x
    ``decay_frames``; ``decay_frames`` 0 gives ``weight`` at every frame. Smooth in t, so
    the fused motion has no jump. Measured on 20 renderings (docs/tracking.md, "Which
    pass, where"): with 30 frames, better than the plain mean where frame 0's automatic fit
    was poor (by up to 21 mm of H95), a little worse where it was right (up to 2.2 mm).
    A fit residual does not tell the two cases apart: the backward pass's residual over the
    first 10 frames over the forward pass's was 0.96 and 1.05 on two poor starts, 0.95 on
    a right one.
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must be in [0, 1], got {weight}")
    if not decay_frames >= 0:
        raise ValueError(f"decay_frames must be >= 0, got {decay_frames}")
    w = np.full(int(n_frames), float(weight))
    if decay_frames > 0:
        w += (1.0 - weight) * np.exp(-np.arange(int(n_frames), dtype=np.float64) / float(decay_frames))
    return w


def backward_start(last: dict) -> dict:
    """The first state of a pass that runs the other way in time: another pass's state
    ``last`` of that frame, a new dict, with its residual history restarted at its own
    residual and its velocity (``velocity`` (75,): pose and translation change per frame)
    turned round, and its ``chain_step`` 0 (the new pass's first state). The backward pass
    starts so from the forward pass's last frame of its window (its next frame is the
    previous one in time), and the third pass (:func:`run_again`) from the backward pass's
    first frame."""
    out = {**last, "residual_history": np.asarray([float(np.asarray(last["residual_m"]))], np.float64),
           "chain_step": np.asarray(0, np.int64)}
    if "velocity" in last:
        out["velocity"] = -np.asarray(last["velocity"], np.float64)
    return out


def inverted_alignment(cloud: Mesh, cloud_next: Mesh, aligned_next: dict | None) -> dict | None:
    """The forward alignment into the next frame turned round: the next frame's cloud moved
    onto this frame, for the backward pass's coarse IK, at the cost of one nearest-neighbour
    query instead of an NRICP of its own.

    ``align`` at frame t+1 moves M_t's vertices x_i (``cloud``) to y_i on frame t+1
    (``aligned_next["vertices"]``). Each vertex z_j of M_t+1 (``cloud_next``) is moved by
    the motion of its nearest y_i turned round: z_j + (x_i - y_i). Where M_t+1 shows what
    M_t did not (a surface turning into view), that is the nearest seen part's motion, as
    the NRICP's stiffness would carry it.

    Parameters
    ----------
    cloud, cloud_next : subsampled point-cloud meshes of frames t and t+1 (camera frame,
        metres)
    aligned_next : the ``align`` stage's result at frame t+1 ({"vertices": (N, 3)}, N =
        ``cloud``'s vertex count), or None

    Returns
    -------
    {"vertices": (M, 3) float32}: M_t+1's vertices on frame t (M = ``cloud_next``'s vertex
    count), as :func:`stages.track.chain.track_frame` reads ``aligned``; None when there is
    no alignment to turn round (no alignment, or not of this cloud, or an empty cloud)
    """
    if aligned_next is None:
        return None
    src = np.asarray(cloud.vertices, np.float64)
    moved = np.asarray(aligned_next["vertices"], np.float64)
    dst = np.asarray(cloud_next.vertices, np.float64)
    if moved.shape != src.shape or len(src) == 0 or len(dst) == 0:
        return None
    nn, _ = nearest_within(dst, moved, np.inf)
    return {"vertices": (dst + (src[nn] - moved[nn])).astype(np.float32)}


@dataclass(frozen=True)
class BackwardParams(TrackParams):
    """The backward pass: ``enabled`` (false: every frame's state is None and ``smooth`` keeps
    the forward pass as it is), ``window_frames`` (the length of each of its journeys, the
    third pass's too; 0: one journey over the whole slice; see :func:`run_backward`),
    ``tiled`` (after the first window, a journey per ``window_frames`` tile, each from the
    forward pass's fit at the tile's last frame; false: the first window alone, the forward
    pass as it is after it), and the chain's knobs (:class:`TrackParams`).
    pipeline.yaml gives the ``track_back`` node ``params_from: track``, so the two passes
    run with the same knobs and ``--set track.x=...`` reaches both (``--set
    track_back.x=...`` sets this pass's own)."""

    enabled: bool = True
    window_frames: int = 60
    tiled: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.window_frames < 0:
            raise ValueError(f"window_frames must be >= 0 (0: the whole slice), got {self.window_frames}")


def in_window(forward: dict, window_frames: int) -> bool:
    """Whether a frame is one of the slice's first ``window_frames`` (0: every frame is), by
    its forward-pass state's ``chain_step`` (the frame's place in the slice; a state without
    it counts as inside)."""
    if window_frames <= 0 or "chain_step" not in forward:
        return True
    return int(np.asarray(forward["chain_step"])) < window_frames


def journey_frames(params: BackwardParams) -> int:
    """The backward pass's segments for the runner (``StageDef.segment``): its journeys'
    length when it is ``tiled``, 0 (one chain) otherwise. At the last frame of every tile
    of that many frames (counted from the slice's first) the runner wires the next frame's
    values as None, so :func:`run_backward` starts a journey there from the forward pass's
    fit, as at the slice's last frame; each journey waits on no other, and they run in
    parallel, each as soon as the forward pass has passed its tile."""
    return params.window_frames if params.enabled and params.tiled else 0


def run_backward(params: BackwardParams, *, model: dict, cloud: Mesh, cloud_next: Mesh | None,
                 aligned_next: dict | None, state_next: dict | None, forward: dict,
                 depth: dict | None = None, meta: dict | None = None, rig: dict | None = None) -> dict:
    """Runner entry point (scope chain, wired ``@next``: it runs from the slice's last frame
    to its first): this frame's state in the backward pass, None when not ``enabled``, and
    when not ``tiled`` at the frames after the slice's first ``window_frames``
    (:func:`in_window`).

    Why journeys of ``window_frames`` (docs/tracking.md, "The later passes' window" and
    "A backward pass per tile"): the later passes are there to mend the start, where the
    forward pass carries frame 0's automatic fit. On a long recording a backward pass
    reaches frame 0 only after every frame of it, and a limb it lost on the way comes
    back with it into the third pass; the two then disagree, and their mean, which
    ``smooth`` outputs, is worse than either (pdance over 177 frames: H95 189 mm against
    the forward pass's 51). So the backward pass starts at the first window's last frame,
    from the forward pass's fit there. ``tiled``: it starts again, from the forward pass's
    fit, at the last frame of every later tile of ``window_frames`` (the runner's segments,
    :func:`journey_frames`: the next frame's values are None there), so every journey is
    at most ``window_frames`` long and ``smooth`` fuses it with the forward pass there,
    for the drift a mean of two passes buys. Not ``tiled``: after the first window the
    output is the forward pass's.

    ``cloud`` is this frame's subsampled point-cloud mesh (camera frame, metres);
    ``cloud_next``, ``aligned_next`` (the ``align`` stage's result at the next frame: this
    cloud moved onto the next frame) and ``state_next`` are the next frame's (None at the
    slice's last frame and, tiled, at each tile's last); ``forward`` is this frame's state in the forward pass
    (``track.state``), taken at the last frame (:func:`backward_start`); ``depth`` and
    ``meta`` give the free-space term its image, as the forward chain's. At every other
    frame the forward alignment is turned round (:func:`inverted_alignment`) and the
    chain's step (:func:`stages.track.chain.track_frame`) fits this frame from the next
    one's state. ``rig``: the ``rig`` stage's arrays, or None to make them here.
    """
    if not params.enabled or not (params.tiled or in_window(forward, params.window_frames)):
        return {"state": None}
    if state_next is None or cloud_next is None:
        return {"state": backward_start(forward)}
    aligned = inverted_alignment(cloud, cloud_next, aligned_next)
    return {"state": _chain_step(params, model, state_next, cloud_next, cloud, aligned, depth, meta, rig)}


def _chain_step(params: TrackParams, model: dict, before: dict, cloud_before: Mesh, cloud: Mesh,
                aligned: dict | None, depth: dict | None, meta: dict | None, rig: dict | None) -> dict:
    """The chain's step (:func:`stages.track.chain.track_frame`) of a pass after the first:
    this frame fitted from the state of the frame before it in the pass (``before``, on
    ``cloud_before``), with the frame's depth for the free-space term when there is one."""
    view = None
    if params.free_space_weight > 0 and depth is not None and meta is not None:
        view = depth_view(depth["depth_mm"], meta["camera"])
    made = None if rig is None else Rig.from_arrays(rig)
    return track_frame(BodyModel.from_arrays(model), before, cloud_before, cloud, aligned, params, view, rig=made)


@dataclass(frozen=True)
class AgainParams(TrackParams):
    """The third pass, forward again from the backward pass's first frame: ``enabled``
    (false: every frame's state is None and ``smooth`` fuses the first two passes, as before
    24 Dec, twenty-sixth), and the chain's knobs (:class:`TrackParams`; pipeline.yaml gives
    the ``track_again`` node ``params_from: track``, as ``track_back``)."""

    enabled: bool = True


def run_again(params: AgainParams, *, model: dict, cloud: Mesh, cloud_prev: Mesh | None, aligned: dict | None,
              state_prev: dict | None, backward: dict | None, backward_prev: dict | None = None,
              depth: dict | None = None, meta: dict | None = None, rig: dict | None = None) -> dict:
    """Runner entry point (scope chain, wired ``@prev``): this frame's state in the third
    pass, the chain forward again from the backward pass's fit of the slice's first frame,
    over the backward pass's first journey (its first window); None when not ``enabled``,
    without a backward pass (``backward`` None), and after that journey: once the
    backward pass's state at the previous frame (``backward_prev``) was a journey's start
    (``chain_step`` 0), or once this pass has stopped (``state_prev`` None after the
    slice's first frame).

    Why (docs/tracking.md, "A third pass"): the forward pass starts from frame 0's
    automatic fit, and where that fit is poor the forward pass carries its error on, so
    the two-pass fusion leans its early frames on the backward pass. The backward pass
    reaches frame 0 after the whole recording and its fit there is the better start. From
    it, the chain's forward step runs again; ``smooth`` fuses this pass with the backward
    one (the plain mean: neither started from frame 0's automatic fit).

    At the slice's first frame (``cloud_prev`` None) the state is the backward pass's
    (``backward``: ``track_back.state`` of this frame), its velocity turned round to point
    forward in time (:func:`backward_start`). At every other frame, the chain's step
    (:func:`stages.track.chain.track_frame`) from the previous frame's state, on
    ``align``'s alignment (``aligned``), as the forward chain runs it. ``cloud``,
    ``cloud_prev``: this and the previous frame's subsampled point-cloud meshes (camera
    frame, metres); ``depth``, ``meta``: the free-space term's image; ``rig``: the ``rig``
    stage's arrays, or None to make them here.
    """
    if not params.enabled or backward is None:
        return {"state": None}
    if cloud_prev is None:  # the slice's first frame
        return {"state": backward_start(backward)}
    if state_prev is None or (backward_prev is not None and int(np.asarray(backward_prev.get("chain_step", -1))) == 0):
        return {"state": None}
    return {"state": _chain_step(params, model, state_prev, cloud_prev, cloud, aligned, depth, meta, rig)}


STAGE = StageDef(
    name="track_back",
    fn=run_backward,
    scope="chain",
    inputs=("model", "cloud", "cloud_next", "aligned_next", "state_next", "forward", "depth", "meta", "rig"),
    outputs={"state": Output("arrays", optional=True)},
    params=BackwardParams,
    libraries=("numpy", "scipy", "fast-simplification", "pykdtree", "qdldl", "open3d"),
    doc="the backward tracking pass (track_back.enabled, on by default): the chain from the last frame to the first, "
        "in journeys of window_frames",
    segment=journey_frames,
)

AGAIN_STAGE = StageDef(
    name="track_again",
    fn=run_again,
    scope="chain",
    inputs=("model", "cloud", "cloud_prev", "aligned", "state_prev", "backward", "backward_prev", "depth", "meta",
            "rig"),
    outputs={"state": Output("arrays", optional=True)},
    params=AgainParams,
    libraries=("numpy", "scipy", "fast-simplification", "pykdtree", "qdldl", "open3d"),
    doc="the third tracking pass (track_again.enabled, on by default): the chain forward again, from the "
        "backward pass's first frame",
)
