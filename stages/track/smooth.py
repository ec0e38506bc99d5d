"""Zero-phase smoothing of a tracked sequence: the ``smooth`` stage (beyond the paper).

The chain (:mod:`stages.track.chain`) fits each frame from the previous one alone, so its
trajectory carries frame-to-frame jitter: each fit moves by a few millimetres within the
sensor noise. The recording is processed whole, so the trajectory can be smoothed
afterwards, looking both ways in time: a Savitzky-Golay filter (a local polynomial fit;
order 2 keeps constant accelerations exactly, so a limb's swing keeps its peak better
than a moving average would) over ``window`` frames,

- of every joint's rotation as a unit quaternion (signs made continuous along time,
  filtered component-wise, renormalised; for rotations that change by less than about 30
  degrees within a window this is the filter of the rotation itself),
- of the root translation (metres, camera frame).

The shape (betas) is left as the tracker held it. Frames the chain flagged as lost are
left as they are (their state is a prediction), and they cut the trajectory: each run of
unflagged frames is filtered on its own (a run shorter than the window with a shorter odd
window, a run too short for the polynomial not at all), so a lost frame never pulls its
neighbours. Joints and the posed body are recomputed from the filtered parameters.

Measured with bench/track.py (docs/tracking.md): mean |drift| about halves on the
synthetic sequences; the Hausdorff figures and joint errors stay within a few percent.

When the pipeline runs the backward pass (``track_back``, on by default, :mod:`stages.track.passes`),
this stage first fuses it with the forward pass, frame by frame, and smooths the result.
With the third pass (``track_again``, on by default: the chain forward again from the
backward pass's first frame), that pass takes the forward pass's place in the fusion.
The backward pass runs in journeys of ``track_back.window_frames`` (60 by default), each
from the forward pass's fit at the last frame of its tile of the slice; the third pass
covers the first. After the first window the output hands over without a jump (the
backward pass's weight rises to 1 over the window's last ``handover_frames``, where it
meets the forward pass's fit), and over each later tile the forward and backward passes
are fused, the backward pass's weight rising from 0 at the tile's first frame to
``backward_weight`` over ``tile_ramp_frames`` (at its last frame it is the forward pass's
fit again). With ``track_back.tiled=false`` the forward pass alone is the output after
the first window.

With the depth frames (``triangulate.depth``, as pipeline.yaml wires them), the fusion is
gated (:func:`gated_weights`): where the fused body lies in space the camera saw empty
more than both passes' own bodies do (a limb the two passes hold in two places, held
between them), a run of such frames takes the pass with the lower free-space share alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from runner.types import Mesh, Output, StageDef
from stages.body.model import BodyModel
from stages.evaluate.conflict import free_space_share
from stages.track.bodyfit import posed_mesh
from stages.track.chain import VISIBILITY_KEYS
from stages.track.freespace import depth_view
from stages.track.passes import fuse_passes, pass_weights


@dataclass(frozen=True)
class SmoothParams:
    """window : frames (odd; 1 or less: off); order : polynomial order (< window);
    where there is a backward pass (:func:`stages.track.passes.pass_weights`):
    backward_weight : its weight in [0, 1] (0: the other pass as it is);
    start_decay_frames : without the third pass, the early frames lean on the backward
    pass: its weight is 1 at frame 0, falling to ``backward_weight`` with this time
    constant (frames; 0: no lean). With the third pass there is no lean: neither of the
    two passes fused started from frame 0's automatic fit. handover_frames: where the later
    passes cover only the slice's first frames (``track_back.window_frames``), over this
    many frames before the window's end the backward pass's weight rises to 1: there it
    started from the forward pass's fit, so the output hands over to the forward pass
    without a jump. tile_ramp_frames: over each tile after the first (``track_back.tiled``),
    the backward pass's weight rises linearly from 0 at the tile's first frame (where the
    output meets the tile before, which ended on the forward pass's fit) to
    ``backward_weight`` over this many frames (0: ``backward_weight`` throughout).
    gate_spread_m, gate_margin, gate_gap_frames, gate_min_frames, gate_ramp_frames: the
    free-space gate (:func:`gated_weights`, with the depth frames): where the two passes
    fused are more than ``gate_spread_m`` apart (:func:`pass_spread`, metres) and their
    fused body's free-space share is more than ``gate_margin`` (a share, 0-1) above both
    passes' own, the frame is in conflict; conflict frames with at most
    ``gate_gap_frames`` frames between them form a run, and a run of at least
    ``gate_min_frames`` of them takes one pass alone, the weight going back to the planned
    one over ``gate_ramp_frames`` frames on each side (``gate_margin`` inf: no gate)."""

    window: int = 7
    order: int = 2
    backward_weight: float = 0.5
    start_decay_frames: float = 30.0
    handover_frames: int = 10
    tile_ramp_frames: float = 30.0
    gate_spread_m: float = 0.03
    gate_margin: float = 0.01
    gate_gap_frames: int = 2
    gate_ramp_frames: int = 3
    gate_min_frames: int = 2

    def __post_init__(self) -> None:
        if self.window > 1 and (self.window % 2 == 0 or not 0 <= self.order < self.window):
            raise ValueError(f"smooth: window must be odd and greater than order, got window {self.window}, "
                             f"order {self.order}")
        if not 0.0 <= self.backward_weight <= 1.0:
            raise ValueError(f"smooth: backward_weight must be in [0, 1], got {self.backward_weight}")
        if not self.start_decay_frames >= 0:
            raise ValueError(f"smooth: start_decay_frames must be >= 0, got {self.start_decay_frames}")
        if self.handover_frames < 0:
            raise ValueError(f"smooth: handover_frames must be >= 0, got {self.handover_frames}")
        if not self.tile_ramp_frames >= 0:
            raise ValueError(f"smooth: tile_ramp_frames must be >= 0, got {self.tile_ramp_frames}")
        if not self.gate_spread_m >= 0 or not self.gate_margin >= 0:
            raise ValueError(f"smooth: gate_spread_m and gate_margin must be >= 0, got {self.gate_spread_m}, "
                             f"{self.gate_margin}")
        for name, low in (("gate_gap_frames", 0), ("gate_ramp_frames", 0), ("gate_min_frames", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v).is_integer() or v < low:
                raise ValueError(f"smooth: {name} must be a whole number >= {low}, got {v!r}")


def _runs(flagged: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop), ...] of the maximal runs of unflagged frames."""
    out, start = [], None
    for t, f in enumerate(np.r_[flagged, True]):
        if not f and start is None:
            start = t
        elif f and start is not None:
            out.append((start, t))
            start = None
    return out


def smooth_rotations(rotvecs: np.ndarray, window: int, order: int) -> np.ndarray:
    """(T, J, 3) axis-angle rotations filtered along T (see the module docstring); a new array."""
    r = np.asarray(rotvecs, np.float64)
    T, J = r.shape[:2]
    q = Rotation.from_rotvec(r.reshape(-1, 3)).as_quat().reshape(T, J, 4)
    # q and -q are the same rotation: flip each frame's sign to agree with the previous one
    flip = np.einsum("tjk,tjk->tj", q[1:], q[:-1]) < 0
    sign = np.cumprod(np.r_[np.ones((1, J)), np.where(flip, -1.0, 1.0)], axis=0)
    q = q * sign[:, :, None]
    qs = savgol_filter(q, window, order, axis=0, mode="interp")
    qs /= np.linalg.norm(qs, axis=2, keepdims=True)
    return Rotation.from_quat(qs.reshape(-1, 4)).as_rotvec().reshape(T, J, 3)


def smooth_states(states: list[dict], params: SmoothParams = SmoothParams()) -> list[dict]:
    """The states with pose and trans filtered over time; the inputs are not modified.

    Parameters
    ----------
    states : T chain states (stages/track/chain.py ``_state``): "pose" (72,) rad axis-angle,
        "trans" (3,) m camera frame, "betas" (10,), "flagged" 0-d bool, and others, kept
    params : SmoothParams

    Returns
    -------
    T new state dicts (same keys; "pose" and "trans" filtered; "joints" is left for the
    caller to recompute)
    """
    out = [dict(s) for s in states]
    if params.window <= 1 or len(states) < 2:
        return out
    flagged = np.array([bool(np.asarray(s.get("flagged", False))) for s in states])
    pose = np.stack([np.asarray(s["pose"], np.float64).reshape(24, 3) for s in states])
    trans = np.stack([np.asarray(s["trans"], np.float64).reshape(3) for s in states])
    for a, b in _runs(flagged):
        n = b - a
        w = min(params.window, n if n % 2 else n - 1)
        if w <= params.order:
            continue
        p = smooth_rotations(pose[a:b], w, params.order)
        tr = savgol_filter(trans[a:b], w, params.order, axis=0, mode="interp")
        for k in range(n):
            out[a + k]["pose"] = p[k].reshape(72)
            out[a + k]["trans"] = tr[k]
    return out


def _covered(states: list, n: int, what: str) -> int:
    """How many of the ``n`` frames, from the first, have a state in ``states``: a pass covers
    the slice or its first frames (``track_back.window_frames``), else a ValueError naming
    the pass."""
    have = np.array([s is not None for s in states] + [False] * max(0, n - len(states)), bool)[:n]
    k = int(np.argmin(have)) if not have.all() else n
    if len(states) > n or have[k:].any() or k == 0:
        missing = int((~have).sum()) + max(0, len(states) - n)
        raise ValueError(f"smooth: the {what} pass has no state for {missing} of {n} frames, and they are not "
                         "the frames after its window")
    return k


def journeys(states: list[dict]) -> list[tuple[int, int]]:
    """[(start, stop), ...]: the backward pass's journeys over the frames it covers
    (``states``, in time order, every one a state), from their ``chain_step``: each journey
    runs backward from its last frame in time (``chain_step`` 0, where it started from the
    forward pass's fit) to its first, its ``chain_step`` one more each frame; one journey
    when a state has no ``chain_step`` (a cache from before 24 Dec, twenty-ninth). A
    ValueError when the steps do not count so."""
    if not states or any("chain_step" not in s for s in states):
        return [(0, len(states))] if states else []
    cs = np.array([int(np.asarray(s["chain_step"])) for s in states])
    bad = np.flatnonzero((cs[:-1] != 0) & (cs[:-1] != cs[1:] + 1))
    if cs[-1] != 0 or len(bad):
        t = int(bad[0]) if len(bad) else len(cs) - 1
        raise ValueError(f"smooth: the backward pass's chain_step does not count down to a journey's start at "
                         f"frame {t} ({cs[t]}, next {cs[t + 1] if t + 1 < len(cs) else 'none'})")
    ends = np.flatnonzero(cs == 0) + 1
    return list(zip([0, *ends[:-1].tolist()], ends.tolist()))


def tile_weights(n: int, weight: float, ramp_frames: float) -> np.ndarray:
    """The backward pass's weight over a tile after the first, ``n`` frames from its first:
    ``weight`` x min(1, t / ``ramp_frames``) (0 at the tile's first frame, where the output
    meets the tile before; ``weight`` throughout with ``ramp_frames`` 0): (n,) float64."""
    t = np.arange(int(n), dtype=np.float64)
    return np.full(int(n), float(weight)) if ramp_frames <= 0 else float(weight) * np.minimum(1.0, t / ramp_frames)


def handover_weights(n: int, weight: float, handover_frames: int) -> np.ndarray:
    """The backward pass's weight over a window of ``n`` frames that ends before the slice
    does: ``weight``, rising linearly to 1 over the last ``handover_frames`` (at the window's
    last frame the backward pass is the forward pass's fit, so the output meets the forward
    pass there): (n,) float64."""
    w = np.full(n, float(weight))
    r = min(handover_frames, n - 1)
    if r > 0:
        w[n - 1 - r:] += (1.0 - weight) * np.linspace(0.0, 1.0, r + 1)
    elif handover_frames > 0 and n:  # a one-frame window: that frame is the forward pass's fit
        w[-1] = 1.0
    return w


def pass_spread(model: BodyModel, first: list[dict], second: list[dict], block: int = 64) -> np.ndarray:
    """How far apart two tracking passes hold the body, frame by frame.

    Parameters
    ----------
    model : BodyModel
    first, second : T states each (``pose`` (72,), ``betas`` (10,), ``trans`` (3,)), frame t
        of both the same frame in time
    block : frames posed at a time (bounds the temporaries: block x N x 3 per pass)

    Returns
    -------
    (T,) float64 metres: the RMS over the body's vertices of the distance between each
    vertex in the two passes' posed bodies (camera frame). 0 where the passes agree; where
    it is large, at least one of them is wrong (a lost limb), and their fused mean may hold
    the limb between the two places.
    """
    if len(first) != len(second):
        raise ValueError(f"pass_spread: the passes differ in length: {len(first)} and {len(second)} frames")
    if block < 1:
        raise ValueError(f"pass_spread: block must be >= 1, got {block}")
    out = np.zeros(len(first))
    for a in range(0, len(first), block):
        v = [model.forward(np.stack([np.asarray(s["pose"], np.float64) for s in states[a:a + block]]),
                           np.stack([np.asarray(s["betas"], np.float64) for s in states[a:a + block]]),
                           np.stack([np.asarray(s["trans"], np.float64) for s in states[a:a + block]])).vertices
             for states in (first, second)]
        out[a:a + block] = np.sqrt(((v[0] - v[1]) ** 2).sum(axis=2).mean(axis=1))
    return out


def gated_weights(model: BodyModel, first: list[dict], second: list[dict], weight: np.ndarray, spread: np.ndarray,
                  views: list, params: SmoothParams, keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The fusion's weights with the free-space gate applied (beyond the paper).

    Where two passes hold a limb in two places, their weighted mean (:func:`fuse_passes`)
    holds it between them: on the real dance's long recording, where one pass kept the
    forearm and the other lost it by 17 cm, the fused forearm lay in space the camera saw
    empty (free-space share 4.4 %, against 1.0 and 2.0 % for the two passes' own bodies) and
    that frame's H95 was worse than either pass's. The depth says which body the camera
    can have seen:

    - a frame is *in conflict* where the passes are more than ``params.gate_spread_m``
      apart and the fused body's free-space share (``stages.evaluate.conflict.
      free_space_share``, the check evaluate's fit.json reports) is more than
      ``params.gate_margin`` above both passes' own shares: the mean is worse than either
      pass, not merely worse than the better one (that is every mean of a good and a bad
      pass, and there the lower share often picks the wrong pass: docs/tracking.md, "The
      free-space gate");
    - conflict frames with at most ``params.gate_gap_frames`` frames between them form a
      run; a run of at least ``params.gate_min_frames`` of them takes one pass alone
      (weight 0: ``first``, 1: ``second``), the one whose share summed over the run's
      conflict frames is lower. One choice per run, not per frame: a single frame's two
      shares are often within noise of each other, and a choice that flips from frame to
      frame would leave the smoothed motion between the passes again;
    - over ``params.gate_ramp_frames`` frames on each side of a run the weight goes
      linearly back to the planned one: at distance k the run pulls the weight towards
      its pass by 1 - k / (ramp + 1) of the way. Runs whose ramps meet add their pulls (so
      the weight goes from one run's pass to the other's without a jump), clipped to
      [0, 1].

    Frames lost in either pass (``flagged``) and frames in ``keep`` keep their planned
    weight (a tile's first frame and a handover's last, where the output meets the forward
    pass's fit). Elsewhere the weights are left as they are.

    Parameters
    ----------
    model : BodyModel
    first, second : n states each (``pose`` (72,), ``betas`` (10,), ``trans`` (3,),
        ``flagged`` ()), the same frames in time; ``second`` is the backward pass
    weight : (n,) the backward pass's planned weights in [0, 1]
    spread : (n,) metres, :func:`pass_spread` of the two
    views : n entries, each a DepthView of the frame, or a callable returning it (only
        the frames the spread selects are read), or None (no gate at that frame)
    params : SmoothParams
    keep : (n,) bool, frames whose planned weight stays (None: none)

    Returns
    -------
    (n,) float64 weights (a new array) and (n,) bool: the frames that took one pass alone
    (the runs' frames, less lost and kept ones; the ramps around them are not counted)
    """
    planned = np.array(weight, np.float64)
    n = len(planned)
    moved = np.zeros(n, bool)
    if not np.isfinite(params.gate_margin) or n == 0:
        return planned, moved
    fixed = np.zeros(n, bool) if keep is None else np.array(keep, bool)
    fixed |= np.array([bool(np.asarray(f["flagged"])) or bool(np.asarray(b["flagged"])) for f, b in zip(first, second)])
    faces = np.asarray(model.faces)
    shares = np.zeros((n, 2))  # the first and second pass's own shares at the conflict frames
    conflict = np.zeros(n, bool)
    for t in np.flatnonzero((np.asarray(spread) > params.gate_spread_m) & ~fixed):
        view = views[t]() if callable(views[t]) else views[t]
        if view is None:
            continue
        fused = fuse_passes([first[t]], [second[t]], planned[t:t + 1])[0]
        states = (fused, first[t], second[t])
        bodies = model.forward(np.stack([np.asarray(s["pose"], np.float64) for s in states]),
                               np.stack([np.asarray(s["betas"], np.float64) for s in states]),
                               np.stack([np.asarray(s["trans"], np.float64) for s in states])).vertices
        share = np.array([free_space_share(view, v, faces) for v in bodies])
        if np.isfinite(share).all() and share[0] - share[1:].max() > params.gate_margin:
            conflict[t] = True
            shares[t] = share[1:]
    hits = np.flatnonzero(conflict)
    runs = [r for r in np.split(hits, np.flatnonzero(np.diff(hits) > params.gate_gap_frames + 1) + 1)
            if len(r) >= params.gate_min_frames] if len(hits) else []
    if not runs:
        return planned, moved
    r = int(params.gate_ramp_frames)
    pull = np.zeros(n)  # each run's pull towards its pass, added up
    target = np.full(n, np.nan)  # the pass a run's frame takes
    for run in runs:
        a, b = int(run[0]), int(run[-1]) + 1
        total = shares[run].sum(axis=0)
        goal = 0.0 if total[0] <= total[1] else 1.0
        target[a:b] = goal
        for k in range(1, r + 1):
            for t in (a - k, b - 1 + k):
                if 0 <= t < n:
                    pull[t] += (1.0 - k / (r + 1)) * (goal - planned[t])
    inside = np.isfinite(target) & ~fixed
    w = np.clip(planned + pull, 0.0, 1.0)
    w[inside] = target[inside]
    w[fixed] = planned[fixed]
    moved[inside] = True
    return w, moved


def run(params: SmoothParams, *, state: list[dict], model: dict, backward: list | None = None,
        again: list | None = None, depth: list | None = None, meta: dict | None = None) -> dict:
    """Runner entry point (sequence scope): per frame, the smoothed state and posed body.

    ``state``: the forward pass's T states (``track.state``); ``backward``: the backward
    pass's (``track_back.state``, in time order), every one None when that pass is off, and
    None after its window when it covers only the slice's first frames; ``again``: the
    third pass's (``track_again.state``), alike. With a backward pass the passes are fused
    first (:func:`stages.track.passes.fuse_passes`) over the frames they cover, then
    smoothed:

    - with the third pass, it and the backward pass, at ``backward_weight`` on every frame;
      each state keeps the forward pass's other keys (frame 0's initialisation record, the
      residuals), with the fused pose, translation and ``flagged`` (lost in both);
    - without it, the forward and backward passes, with
      :func:`stages.track.passes.pass_weights`' weights (the early frames leaning on the
      backward pass).

    Those are the frames of the backward pass's first journey (:func:`journeys`; the
    third pass must cover the same). Where the first window ends before the slice does,
    with the third pass its last ``handover_frames`` lean on the backward pass
    (:func:`handover_weights`), which there meets the forward pass. Over each later
    journey of a tiled backward pass (``track_back.tiled``), the forward and backward
    passes are fused, with :func:`tile_weights`; after the first window of one that is not
    tiled, the forward pass as it is. Without a backward pass the forward pass is smoothed
    as it is. Each state then carries ``backward_weight`` () (NaN without a backward pass
    or where it has no state: where the forward pass alone is the output),
    ``pass_spread_m`` () (:func:`pass_spread` of the two passes fused at that frame,
    before the fusion; NaN where one pass alone made it), ``gated`` () bool (the free-space
    gate took one pass alone there, :func:`gated_weights`; ``backward_weight`` is then 0 or
    1) and ``passes`` () int64 (how many passes were run: 1, 2 or 3), and no longer the
    chain's ``visible_ids`` (``VISIBILITY_KEYS``).

    ``depth``: T {"depth_mm": (H, W) uint16} segmented depth frames (triangulate's, as the
    tracker saw them) and ``meta`` the sequence's (its camera): the free-space gate's
    input; without them there is no gate.
    """
    bm = BodyModel.from_arrays(model)
    back = [] if backward is None else list(backward)
    third = [] if again is None else list(again)
    T = len(state)
    w = np.full(T, np.nan)
    spread = np.full(T, np.nan)
    gated = np.zeros(T, bool)
    passes = 1
    views = _lazy_views(depth, meta, T)

    def gate(first: list[dict], second: list[dict], a: int, b: int, keep: tuple[int, ...] = ()) -> None:
        """The free-space gate over frames a..b-1; ``keep``: frames (from a) whose planned
        weight stays, where the output meets the forward pass's fit."""
        fixed = np.zeros(b - a, bool)
        fixed[list(keep)] = True
        w[a:b], gated[a:b] = gated_weights(bm, first, second, w[a:b], spread[a:b], views[a:b], params, fixed)

    if any(b is not None for b in back):
        k = _covered(back, T, "backward")
        trips = journeys(back[:k])
        n = trips[0][1]  # the first journey's frames
        if any(a is not None for a in third):
            n_third = _covered(third, T, "third")
            if n_third != n:
                raise ValueError(f"smooth: the backward pass's first journey covers the first {n} of {T} frames "
                                 f"and the third pass {n_third}; they must cover the same frames")
            w[:n] = (handover_weights(n, params.backward_weight, params.handover_frames) if n < T
                     else np.full(n, params.backward_weight))
            spread[:n] = pass_spread(bm, third[:n], back[:n])
            gate(third[:n], back[:n], 0, n, (n - 1,) if n < T else ())  # the handover's last frame
            fused = fuse_passes(third[:n], back[:n], w[:n])
            state = [{**s, "pose": f["pose"], "trans": f["trans"], "flagged": f["flagged"]}
                     for s, f in zip(state[:n], fused)] + list(state[n:])
            passes = 3
        else:
            w[:n] = pass_weights(n, params.backward_weight, params.start_decay_frames)
            spread[:n] = pass_spread(bm, state[:n], back[:n])
            gate(state[:n], back[:n], 0, n)
            state = fuse_passes(state[:n], back[:n], w[:n]) + list(state[n:])
            passes = 2
        for a, b in trips[1:]:  # a tiled backward pass's later journeys, fused with the forward pass
            w[a:b] = tile_weights(b - a, params.backward_weight, params.tile_ramp_frames)
            spread[a:b] = pass_spread(bm, state[a:b], back[a:b])
            gate(state[a:b], back[a:b], a, b, (0, b - a - 1))  # where it meets the tile before; its start
            state = list(state[:a]) + fuse_passes(state[a:b], back[a:b], w[a:b]) + list(state[b:])
    # the chain's visible vertex ids belong to its own fits, not to the fused, smoothed ones
    states = [{k: v for k, v in s.items() if k not in VISIBILITY_KEYS} for s in smooth_states(state, params)]
    bodies = []
    for t, s in enumerate(states):
        body, joints = posed_mesh(bm, s["pose"], s["betas"], s["trans"])
        s["joints"] = joints
        s["backward_weight"] = np.asarray(w[t], np.float64)
        s["pass_spread_m"] = np.asarray(spread[t], np.float64)
        s["gated"] = np.asarray(gated[t])
        s["passes"] = np.asarray(passes, np.int64)
        bodies.append(Mesh(body.vertices, body.faces))
    return {"state": states, "body": bodies}


def _lazy_views(depth: list | None, meta: dict | None, n: int) -> list:
    """n entries for :func:`gated_weights`: each a callable making the frame's DepthView
    from ``depth[t]["depth_mm"]`` and ``meta["camera"]`` (made only when the gate reads it),
    or all None without depth frames; a ValueError when their count is not ``n`` or there
    is no camera."""
    if not depth:
        return [None] * n
    if len(depth) != n:
        raise ValueError(f"smooth: {len(depth)} depth frames for {n} tracked frames")
    if meta is None or "camera" not in meta:
        raise ValueError("smooth: depth frames given without the sequence's meta camera")
    camera = meta["camera"]
    return [(lambda f=d: depth_view(np.asarray(f["depth_mm"]), camera)) for d in depth]


STAGE = StageDef(
    name="smooth",
    fn=run,
    scope="sequence",
    inputs=("state", "model", "backward", "again", "depth", "meta"),
    outputs={"state": Output("arrays", fanout=True), "body": Output("mesh", fanout=True)},
    params=SmoothParams,
    libraries=("numpy", "scipy"),
    doc="the tracking passes fused (the backward pass with the third, or with the forward one; after the first "
        "window, with the forward one), one pass alone where their mean lies in space the depth saw empty (the "
        "free-space gate), then zero-phase Savitzky-Golay smoothing of the tracked pose and translation over time",
)
