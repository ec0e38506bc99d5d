"""The per-frame tracking chain of the paper's section 4, one cached step per frame.

For frame t with the previous fit S_{t-1} (pose, betas, trans) and the point-cloud meshes
M_{t-1}, M_t (triangulate's subsampled meshes) with their SIHKS descriptors:

1. mesh alignment: non-rigid ICP of M_{t-1} onto M_t with SIHKS landmarks matched within
   a small neighbourhood gives M'_{t-1}, the previous cloud moved to frame t (the
   ``align`` stage in stages/track/nricp.py: it needs no body state, so it is its own
   cached step and runs ahead of this chain);
2. coarse IK: markers on every bone of S_{t-1} follow the motion of their nearest
   (visible) points of M_{t-1} to M'_{t-1} -> rho_t;
3. fine NRICP: a coarse sub-mesh of the posed body rho_t onto M_t without landmarks;
4. IK again, from rho_t's markers to their NRICP positions -> rho''_t;
5. refinement of pose with the paper's energy (data, joint-limit, temporal terms)
   against M_t -> S_t; the shape estimated at frame 0 is held (``refine_shape``). Beyond
   the paper, with frame t's segmented depth image, a free-space term
   (:mod:`stages.track.freespace`) pulls back body vertices that lie in front of the
   measured surface or outside the silhouette: limbs that no point pulls.

Every proposal is scored by its data residual (mean distance of M_t's points to the
visible body; with the depth image, plus the free-space term as the refinement weighs it:
a limb put into seen free space explains the other points as well), together with the
previous fit, the previous fit moved by the clouds'
centroid shift and the constant-velocity prediction; IK and NRICP start from the best so
far, and the refinement from the best of all. Measured on synthetic sequences, the flow
of step 1 is poor on fast limbs (docs/tracking.md), and an unguarded coarse IK moved the
well-fitted torso by 5-20 mm per frame; the prediction is where fast hands are.

Frame 0 (no previous state) is initialised by :mod:`stages.track.init`; without
markers.json the kept fit's shape is then refitted from perturbed starts
(:func:`_shape_restarts`).

Lost track: a frame with too few points, or whose fit residual is far above the
sequence's typical residual, is flagged; its state is then the prediction (the previous
pose, moved by the cloud's centroid shift), and tracking goes on from there.

All geometry in the camera frame, metres, OpenCV axes.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from runner.types import Mesh, Output, StageDef
from stages.body.limits import JointLimits, load_joint_limits
from stages.body.model import BodyModel, facing, heading_kind
from stages.body.names import SMPL_JOINTS
from stages.seq.camera import Camera
from stages.track import init as track_init
from stages.track.bodyfit import fit_residual, make_sub_body, nearest_within, posed_mesh, visible_ids
from stages.track.freespace import DepthView, depth_view, free_space_targets
from stages.track.ik import IKParams, solve_ik
from stages.track.nricp import NricpParams, nricp
from stages.track.refine import RefineParams, refine
from stages.track.rig import Rig, rig_for
from stages.track.triangulate import subsample_mesh

log = logging.getLogger(__name__)

HISTORY = 15  # residuals kept in the state for the typical-residual estimate
# frame 0, automatic start: the other finalist's two-sided residual under this x the kept
# fit's (``heading_margin``; below 1 it fits better) makes a warning (log, report) that front and
# back may be swapped
HEADING_WARN_MARGIN = 1.05


@dataclass(frozen=True)
class TrackParams:
    """Knobs of the chain (distances in metres).

    fine_steps, fine_iters : the fine NRICP's stiffness steps and solves per step (step 3 of
        the chain); ``fine_steps`` 0 skips it and the IK after it (step 4)
    ik_tol_m : the IK's ``IKParams.tol_m``: it stops once an undamped step gains under 1 %
        of this (metres of RMS marker error), or the markers are this close
    refine_rel_tol : RefineParams.rel_tol: the per-frame refinement stops after an accepted
        step that lowers its energy by under this fraction (0: it runs ``refine_iters``
        accepted steps)
    refine_tangential : RefineParams.tangential_weight (1 = the paper's point-to-point E1)
    refine_gamma_extremities : factor on the temporal weight of wrists, hands, ankles, feet
    refine_twist_prior : pose prior (per rad^2 from rest) on TWISTS only: the neck's and the
        head's turn about the vertical, the wrists' roll. One view barely sees them (the
        automatic start turns pdance_front's head 126 degrees against its torso), but held
        near rest they changed which basin frame 0 fell in (bench/init.py's `away` start
        fitted facing): off, docs/tracking.md ("The drift against its floor")
    refine_points : cloud points (even subset of mesh_sub) for scoring and refinement
    refine_max_pair_m : farthest point-to-body pair in the per-frame refinement: a limb that
        moved farther than this between frames is not pulled back (pdance: 0.1 left its arms
        behind for good, H95 185 mm; 0.2 caught them within ~15 frames, H95 99 mm)
    init_max_pair_m : farthest point-to-body pair in the frame-0 fits
    init_limb_rounds : automatic initialisation: rounds of limb search (init.limb_search) and
        refinement after the first fit, each kept only when it lowers the two-sided residual
        below ``init_limb_gain`` x the current one's (a standing start gains 1-2 %, and more
        shape iterations there fit the body further into the clothes: demo H95 24 -> 28 mm)
    init_limb_per_limb : automatic initialisation: besides the greedy limb search, each
        limb's best few candidates of a finer grid (init.limb_hypotheses) are refined and
        judged by the two-sided residual in every round (0: the greedy search alone). An
        unrefined candidate's sub-body score misjudges it: pdance_front's frame 0 kept a leg
        folded onto its twin (H95 206 -> 68 mm with 2; docs/tracking.md)
    init_mirror_tolerance : automatic initialisation: a limb hidden behind the body
        (init.mirror_hidden_limbs: side-on, the far arm or leg) set to its twin's mirror image
        and refined is kept unless its two-sided residual exceeds this x the current one's
    predict : also propose the constant-velocity prediction
    heading_warn_margin : frame 0, automatic start: warn (log, report) when the other told
        heading's two-sided residual is under this x the kept fit's (``heading_margin``)
    init_heading : frame 0 without markers.json: "auto" searches the heading; "facing" or
        "away" says it (the fix the heading warning suggests, short of a markers.json)
    markers_shape, markers_sd_m : frame 0 from markers.json: solve the shape with the pose on
        the joints (``init.from_markers``; False: hold the mean shape, as before 25 Dec,
        thirty-eighth), under a unit-variance shape prior weighed against ``markers_sd_m``
        metres of error per joint coordinate (0: no prior). The default, 2 cm, is the
        synthetic markers' own noise; for rougher markers say so: with markers 5 cm off, a
        mean-shape subject's frame 0 is 16-39 mm off at 0.05, 17-72 at 0.02 and 15-21 with
        the mean shape held (docs/tracking.md, "How far to trust the markers")
    stature_m : the subject's height, metres, soles to crown standing straight (the rest pose;
        0: not told). When told, frame 0's fits after the automatic hypotheses are chosen (the
        limb rounds, the mirror, the shape restarts; from markers.json, the refinement) hold
        the shape to it (RefineParams.stature_m, ``stature_weight``); the hypotheses
        themselves are fitted and judged as untold, so that the height cannot move which of
        them wins (told from the start, a 1.91 m subject's frame 0 went 16 -> 21 mm of joint
        error, 17 told after). One view leaves the height open (a taller body
        crouching fits about as well as a shorter one standing straight), and the automatic
        start comes out about 3 cm short on average (8 random builds; docs/tracking.md,
        "Random builds, and a told height"). The shape is held after frame 0, so this is the
        height of every frame's body. It is for the shape: the tracking moved both ways (four
        random builds, automatic: mean joint error 18.6 -> 17.9 mm, single runs -4.8 to +5.0)
    stature_weight : RefineParams.stature_weight, per m^2 off the told height
    free_space_weight : the per-frame refinement's free-space term (RefineParams.free_space_weight),
        per body vertex in seen free space, relative to one cloud point; 0 turns it off. It
        needs the frame's depth image (``run``'s ``depth`` and ``meta``; without them it is
        off)
    free_space_tol_m, free_space_margin_px : a vertex is in free space when it lies this much
        in front of the measured depth, or this many pixels outside the silhouette
    free_space_max_m : per frame, a vertex farther outside the silhouette than this (sideways,
        metres) says nothing: the term only knows the *nearest* allowed place, and where a limb
        moved far since the last frame (an arm raised over 4 frames) that pulled it behind the
        body (joints 145-173 mm off against 20-28 without the term; docs/tracking.md)
    free_space_skip : joints whose vertices the term leaves out: hands and feet, which the
        sensor resolves poorly (with the feet in, a kick's foot was twisted for 25 frames)
    free_space_init_weight, free_space_init_skip : the same term in frame 0's automatic fits
        (not from markers.json), where no previous frame can mislead it. Hands and feet are
        left out there too: with the hands tested, pjump's start went wrong (60 frames: H50
        18.7 -> 25.7 mm; docs/tracking.md)
    init_shape_restarts, init_shape_restart_sd, init_shape_seed : automatic frame 0: after the
        limb search and mirror, refit from this many starts whose betas are the kept ones
        plus normal noise of this standard deviation (per unit beta; seeded: the same input
        gives the same start), each kept when it lowers the data residual with the
        free-space term (what the fit minimises, ``_score``). One view's shape fit stops in
        a local minimum that the sensor noise picks (docs/tracking.md); 0 turns it off
    score_free_space : with a depth view, the refinement's start candidates (previous fit,
        prediction, centroid shift, coarse IK, IK again) are scored by their data residual plus
        the free-space term as the refinement weighs it (``_score``), not by the residual alone
    init_lookahead_frames, init_start_vertices, init_lookahead_gain : automatic frame 0, when
        ``run`` is given the first frames (``*_head``, pipeline.yaml's ``@head`` wires):
        frame 0 is fitted from its own cloud and from its full mesh decimated to each of
        ``init_start_vertices`` vertices, each fit is tracked ``init_lookahead_frames``
        frames ahead, and the start whose frames fit best (lowest mean residual) is kept; one
        other than frame 0's own cloud only when its mean residual is under
        ``init_lookahead_gain`` x the own one's (starts that fit alike are a tie, not a
        choice: the demo's three within 0.6 %). Frame 0's basin moves with tiny changes of
        the cloud, and neither residual of frame 0 itself tells the better start; the frames
        after it do (docs/tracking.md, "Frame 0 judged by the frames after it"). 0 frames or
        no other decimation turns it off; the wires bound how far it can look
    init_lookahead_rivals : with the look ahead, each start also offers its other told
        heading's fit and the limb search's runner-up (the best refined limb hypothesis it
        did not keep), each after the shape restarts; all are tracked ahead and judged
        alike (a rival of start 0 too needs ``init_lookahead_gain``). Frame 0's residual
        hardly tells the runner-up's basin from the kept fit's; the frames after it picked
        the runner-up in 3 of 9 real cases, each better over 60 frames (docs/tracking.md,
        "Rivals"). About a third more of frame 0's time
    init_pick_final : automatic frame 0 with the free-space term (a depth view): of the two
        told headings' fits, keep the one with the lower two-sided residual after its limb
        search and mirror (else, and always without the term, the better finalist before
        them: without it this rule fitted pjump turned away; docs/tracking.md)
    """

    markers_per_bone: int = 8
    sub_body_vertices: int = 1500
    max_corr_m: float = 0.10
    fine_steps: int = 3
    fine_iters: int = 2
    ik_iters: int = 50
    ik_damping: float = 0.02
    ik_tol_m: float = 1e-5
    refine_iters: int = 12
    refine_rel_tol: float = 0.0
    refine_outer: int = 3
    refine_gamma: float = 1.0
    refine_shape: bool = False  # shape is estimated at frame 0 (init), then held: per-frame shape jitters
    refine_points: int = 2000
    refine_tangential: float = 0.3
    refine_max_pair_m: float = 0.2
    refine_gamma_extremities: float = 1.0  # factor on refine_gamma for wrists, hands, ankles, feet
    refine_hand_prior: float = 0.0  # pose prior (per rad^2 from rest) on the wrists and hands (off: see docs)
    refine_twist_prior: float = 0.0  # pose prior (per rad^2 from rest) on TWISTS (off: see docs)
    min_points: int = 300
    flag_factor: float = 3.0
    flag_floor_m: float = 0.02
    init_screen_iters: int = 6
    init_refine_iters: int = 30
    init_max_pair_m: float = 0.1
    init_limb_rounds: int = 2
    init_limb_gain: float = 0.9
    init_limb_per_limb: int = 2
    init_mirror_tolerance: float = 1.05
    predict: bool = True  # also start from the constant-velocity prediction when it fits better
    heading_warn_margin: float = HEADING_WARN_MARGIN
    init_heading: Literal["auto", "facing", "away"] = "auto"
    markers_shape: bool = True
    markers_sd_m: float = track_init.MARKER_SD_M
    stature_m: float = 0.0
    stature_weight: float = RefineParams.stature_weight
    free_space_weight: float = 0.3
    free_space_tol_m: float = 0.03
    free_space_margin_px: float = 3.0
    free_space_max_m: float = 0.1
    free_space_init_weight: float = 0.3
    free_space_skip: tuple[str, ...] = ("left_hand", "right_hand", "left_foot", "right_foot")
    free_space_init_skip: tuple[str, ...] = ("left_hand", "right_hand", "left_foot", "right_foot")
    init_pick_final: bool = True
    score_free_space: bool = True
    init_shape_restarts: int = 4
    init_shape_restart_sd: float = 1.0
    init_shape_seed: int = 0
    init_lookahead_frames: int = 5
    init_start_vertices: tuple[int, ...] = (2400, 1700)
    init_lookahead_gain: float = 0.98
    init_lookahead_rivals: bool = True

    def __post_init__(self) -> None:
        if not self.markers_sd_m >= 0:
            raise ValueError(f"markers_sd_m must be >= 0 (metres), got {self.markers_sd_m}")
        if not (self.stature_m == 0 or 0.5 <= self.stature_m <= 2.6):
            raise ValueError(f"stature_m must be 0 (not told) or a person's height in metres (0.5-2.6), "
                             f"got {self.stature_m}")
        if not self.stature_weight > 0:
            raise ValueError(f"stature_weight must be > 0 (per m^2), got {self.stature_weight}")
        if self.init_lookahead_frames < 0:
            raise ValueError(f"init_lookahead_frames must be >= 0, got {self.init_lookahead_frames}")
        if any(n < 4 for n in self.init_start_vertices):
            raise ValueError(f"init_start_vertices must each be >= 4, got {self.init_start_vertices}")
        if not 0.0 < self.init_lookahead_gain <= 1.0:
            raise ValueError(f"init_lookahead_gain must be in (0, 1], got {self.init_lookahead_gain}")


VISIBILITY_KEYS = ("visible_ids", "visible_key")  # what _state keeps of a fit's visibility; only its own fit's


def visibility_key(pose, betas, trans) -> np.ndarray:
    """(16,) uint8: a digest of the exact float64 bytes of pose (72,), betas (10,) and
    trans (3,), naming the posed body a state's ``visible_ids`` belong to."""
    h = hashlib.blake2b(digest_size=16)
    for a, n in ((pose, 72), (betas, 10), (trans, 3)):
        h.update(np.asarray(a, np.float64).reshape(n).tobytes())
    return np.frombuffer(h.digest(), np.uint8).copy()


def _next_step(prev: dict) -> int:
    """The ``chain_step`` of the state that follows ``prev`` in its pass."""
    return int(np.asarray(prev.get("chain_step", -1))) + 1


def _state(pose, betas, trans, joints, residual, history, flagged, n_points, velocity=None,
           heading_margin: float = float("nan"), visible: np.ndarray | None = None, step: int = 0) -> dict:
    """The chain's state port; ``velocity`` (75,) is pose (72) and trans (3) change per frame;
    ``heading_margin`` is frame 0's (``initial_frame``), NaN at every other frame; ``step``
    (kept as ``chain_step``, int64 ()): the frames since the pass's first state, 0 there (in
    the forward pass, the frame's place in the slice: the backward pass's window reads it).
    ``visible``: the ids of the vertices the camera sees on the body posed by this state,
    when the fit computed them; they are kept as ``visible_ids`` (int32) with
    ``visible_key`` (:func:`visibility_key` of this state's pose, betas and trans), so that
    the next frame's step reuses them instead of ray-casting the same body again, and only
    while the state's parameters are the ones they were computed for (a fused or edited
    state's key no longer matches)."""
    extra = {} if visible is None else {"visible_ids": np.asarray(visible, np.int32),
                                        "visible_key": visibility_key(pose, betas, trans)}
    return {**extra,
        "heading_margin": np.asarray(float(heading_margin), np.float64),
        "pose": np.asarray(pose, np.float64).reshape(72),
        "betas": np.asarray(betas, np.float64).reshape(10),
        "trans": np.asarray(trans, np.float64).reshape(3),
        "joints": np.asarray(joints, np.float64).reshape(24, 3),
        "residual_m": np.asarray(residual, np.float64),
        "residual_history": np.asarray(history, np.float64),
        "flagged": np.asarray(bool(flagged)),
        "n_points": np.asarray(int(n_points), np.int64),
        "velocity": np.zeros(75) if velocity is None else np.asarray(velocity, np.float64).reshape(75),
        "chain_step": np.asarray(int(step), np.int64),
    }


@dataclass(frozen=True)
class _FreeSpaceScore:
    """What a candidate's score needs for the free-space part: frame t's depth view, the
    tested body vertices (``_free_space_ids``) and the chain's parameters."""

    view: DepthView
    ids: np.ndarray
    params: TrackParams


class _Posed:
    """The posed body and its visible vertex ids, for one shape, computed once per (pose,
    translation): one frame's fit poses the same candidates several times (to score them,
    to pick their markers, to test what they see), and ray-casting the body's visibility is
    the costly part. Keys are the exact bytes of pose (72,) and translation (3,), so a hit
    is the same computation's result, bit for bit. Lives for one call of
    :func:`track_frame`."""

    def __init__(self, model: BodyModel, betas: np.ndarray) -> None:
        self.model, self.betas = model, betas
        self._memo: dict[tuple[bytes, bytes], tuple[Mesh, np.ndarray]] = {}

    @staticmethod
    def _key(pose, trans) -> tuple[bytes, bytes]:
        return np.asarray(pose, np.float64).tobytes(), np.asarray(trans, np.float64).tobytes()

    def __call__(self, pose, trans) -> tuple[Mesh, np.ndarray]:
        """(the posed body, with vertex normals; (V,) int64 ids of its vertices the camera sees)."""
        key = self._key(pose, trans)
        if key not in self._memo:
            body, _ = posed_mesh(self.model, pose, self.betas, trans)
            self._memo[key] = (body, visible_ids(body, closed=self.model.closed_surface))
        return self._memo[key]

    def seen(self, pose, trans, ids: np.ndarray) -> None:
        """Take ``ids`` as the visible vertex ids of the body at (pose, translation), with this
        shape: the result of :func:`visible_ids` on it, computed before (a state's
        ``visible_ids``; the caller checks its ``visible_key``)."""
        key = self._key(pose, trans)
        if key not in self._memo:
            body, _ = posed_mesh(self.model, pose, self.betas, trans)
            self._memo[key] = (body, np.asarray(ids, np.int64))


def _score(model: BodyModel, pts: np.ndarray, pose, betas, trans, fs: _FreeSpaceScore | None = None,
           posed: _Posed | None = None) -> float:
    """Score of a candidate (metres, lower is better): the mean distance of the points (P, 3)
    to the visible body; with ``fs``, plus the free-space term as the refinement weighs it
    (each tested vertex in seen free space adds ``free_space_weight`` x its distance to its
    target, per point). ``posed``: the frame's :class:`_Posed` for ``betas``, reused."""
    if posed is None:
        body, _ = posed_mesh(model, pose, betas, trans)
        seen = visible_ids(body, closed=model.closed_surface)
    else:
        body, seen = posed(pose, trans)
    score = fit_residual(pts, body.vertices[seen])
    if fs is not None and fs.params.free_space_weight > 0 and len(pts):
        p = fs.params
        v = body.vertices[fs.ids]
        idx, tgt = free_space_targets(fs.view, v, p.free_space_tol_m, p.free_space_margin_px, p.free_space_max_m)
        score += p.free_space_weight * float(np.linalg.norm(v[idx] - tgt, axis=1).sum()) / len(pts)
    return score


def _ik(model, targets, ids, pose, betas, trans, params: TrackParams, limits: JointLimits | None = None):
    if len(ids) < 8:
        return pose, trans
    res = solve_ik(model, targets, ids, pose, betas, trans,
                   IKParams(n_iter=params.ik_iters, damping=params.ik_damping, tol_m=params.ik_tol_m), limits=limits)
    return res.pose, res.trans


EXTREMITIES = ("left_wrist", "right_wrist", "left_hand", "right_hand", "left_ankle", "right_ankle",
               "left_foot", "right_foot")


HANDS = ("left_wrist", "right_wrist", "left_hand", "right_hand")


# pose components (joint, axis of the rest frame) that one view barely constrains: the turn
# of the neck and head about the vertical (a head is nearly round seen in depth), and the
# wrists' roll about the forearm (along x in the rest T pose)
TWISTS = (("neck", "y"), ("head", "y"), ("left_wrist", "x"), ("right_wrist", "x"))


def _pose_prior(params: TrackParams) -> tuple[float, ...]:
    """(72,) pose-prior weights: ``refine_hand_prior`` on HANDS' components,
    ``refine_twist_prior`` on TWISTS, or () when both are 0."""
    if not (params.refine_hand_prior or params.refine_twist_prior):
        return ()
    w = np.repeat([params.refine_hand_prior if n in HANDS else 0.0 for n in SMPL_JOINTS], 3)
    for name, axis in TWISTS:
        w[3 * SMPL_JOINTS.index(name) + "xyz".index(axis)] += params.refine_twist_prior
    return tuple(float(x) for x in w)


def _temporal_weights(params: TrackParams) -> tuple[float, ...]:
    """(24,) per-joint factors of the temporal term: ``refine_gamma_extremities`` on EXTREMITIES."""
    return tuple(params.refine_gamma_extremities if n in EXTREMITIES else 1.0 for n in SMPL_JOINTS)


def _refine(model, cloud_pts, pose, betas, trans, prev_pose, params: TrackParams, *, iters, shape,
            max_pair_m: float = 0.1, view: DepthView | None = None, fs_ids: np.ndarray | None = None,
            fs_weight: float | None = None, fs_max_m: float | None = None, limits: JointLimits | None = None,
            rel_tol: float = 0.0):
    pts = np.asarray(cloud_pts, np.float64)
    if view is not None and fs_ids is None:
        fs_ids = _free_space_ids(model, params)
    if len(pts) > params.refine_points:  # an even, deterministic subset
        pts = pts[np.linspace(0, len(pts) - 1, params.refine_points).astype(np.int64)]
    res = refine(model, pts, pose, betas, trans, pose_prev=prev_pose,
                 params=RefineParams(gamma=params.refine_gamma if prev_pose is not None else 0.0,
                                     n_outer=params.refine_outer, max_iter=iters, rel_tol=rel_tol,
                                     optimise_shape=shape,
                                     stature_m=params.stature_m if shape else 0.0,
                                     stature_weight=params.stature_weight,
                                     tangential_weight=params.refine_tangential,
                                     temporal_weights=_temporal_weights(params), pose_prior=_pose_prior(params),
                                     max_pair_m=max_pair_m,
                                     free_space_weight=params.free_space_weight if fs_weight is None else fs_weight,
                                     free_space_tol_m=params.free_space_tol_m,
                                     free_space_margin_px=params.free_space_margin_px,
                                     free_space_max_m=params.free_space_max_m if fs_max_m is None else fs_max_m),
                 view=view, free_space_ids=fs_ids, limits=limits)
    return res.pose, res.betas, res.trans


def _free_space_ids(model: BodyModel, params: TrackParams, sub_ids: np.ndarray | None = None,
                    skip_names: tuple[str, ...] | None = None) -> np.ndarray:
    """The body vertices the free-space term tests: the sub-body's (``sub_ids`` when the caller
    has them; about even over the surface, where the raw vertices crowd the hands and the
    face), less those of the joints ``skip_names`` (default ``free_space_skip``)."""
    ids = make_sub_body(model, params.sub_body_vertices).ids if sub_ids is None else np.asarray(sub_ids, np.int64)
    names = params.free_space_skip if skip_names is None else skip_names
    if not names:
        return ids
    owner = np.argmax(np.asarray(model.weights)[ids], axis=1)
    bad = sorted(set(names) - set(SMPL_JOINTS))
    if bad:
        raise ValueError(f"free_space_skip: unknown joints {bad}; joints are {list(SMPL_JOINTS)}")
    skip = [SMPL_JOINTS.index(n) for n in names]
    return ids[~np.isin(owner, skip)]


def track_frame(model: BodyModel, prev: dict, cloud_prev: Mesh, cloud: Mesh, aligned: dict | None,
                params: TrackParams = TrackParams(), view: DepthView | None = None, rig: Rig | None = None) -> dict:
    """One step of the chain: the fit of frame t from the state of frame t-1.

    Parameters
    ----------
    model : BodyModel
    prev : state dict of frame t-1 (see :func:`_state`)
    cloud_prev, cloud : Mesh, subsampled point-cloud meshes M_{t-1} and M_t
    aligned : the ``align`` stage's result for frame t: {"vertices": (N, 3)} M_{t-1}'s
        vertices moved onto frame t by NRICP with SIHKS landmarks (step 1); None when the
        alignment had nothing to work with (the markers then stay where they are)
    view : frame t's segmented depth (:func:`stages.track.freespace.depth_view`) for the
        refinement's free-space term (``free_space_weight``), or None
    rig : the model's sub-body and markers (:mod:`stages.track.rig`), made once for the
        chain; None (or one made for other parameters) makes them here

    Returns
    -------
    state dict of frame t: pose (72,), betas (10,), trans (3,), joints (24, 3), residual_m,
    residual_history, flagged, n_points, chain_step (``prev``'s plus one)
    """
    pose0, betas, trans0 = prev["pose"], prev["betas"], prev["trans"]
    history = np.asarray(prev["residual_history"], np.float64)
    pts = np.asarray(cloud.vertices, np.float64)
    if len(pts) < params.min_points or len(cloud.faces) == 0:
        return _predicted(model, prev, cloud_prev, cloud, history)
    score_pts = pts[np.linspace(0, len(pts) - 1, min(len(pts), params.refine_points)).astype(np.int64)]
    rig = rig_for(model, params.sub_body_vertices, params.markers_per_bone, rig)
    sub = rig.sub
    fs_ids = None if view is None else _free_space_ids(model, params, sub.ids)
    fs = _FreeSpaceScore(view, fs_ids, params) if view is not None and params.score_free_space else None
    # candidates for the refinement's start, each scored by its data residual (with the frame's
    # depth view, plus the free-space term, as the refinement weighs it): steps 2-4 can
    # only help (on fast limbs the frame-to-frame flow is poor; a bad IK never replaces a good start)
    cands = [(pose0, trans0)]
    vel = np.asarray(prev.get("velocity", np.zeros(75)), np.float64)
    if params.predict and np.any(vel):  # constant-velocity prediction
        cands.append((pose0 + vel[:72], trans0 + vel[72:]))
    # the previous pose moved so that its visible surface's centroid meets the cloud's (recovers
    # from a wrong translation, e.g. after a lost frame's prediction)
    posed = _Posed(model, betas)
    if "visible_ids" in prev and np.array_equal(prev.get("visible_key"), visibility_key(pose0, betas, trans0)):
        posed.seen(pose0, trans0, prev["visible_ids"])  # frame t-1's fit ray-cast this body already
    body_prev, seen_prev = posed(pose0, trans0)
    seen = body_prev.vertices[seen_prev]
    if len(seen):
        cands.append((pose0, trans0 + pts.mean(axis=0) - seen.mean(axis=0)))
    scores = [_score(model, score_pts, p, betas, t, fs, posed) for p, t in cands]
    start_pose, start_trans = cands[int(np.argmin(scores))]

    # 1. mesh alignment M_{t-1} -> M'_{t-1}: the align stage's displacement field
    prev_pts = np.asarray(cloud_prev.vertices, np.float64)
    if aligned is not None and np.shape(aligned["vertices"]) == prev_pts.shape:
        flow = np.asarray(aligned["vertices"], np.float64) - prev_pts
    else:
        flow = np.zeros_like(prev_pts)

    # 2. coarse IK: markers of S_{t-1} follow their nearest visible cloud points
    markers = rig.markers
    vis = np.zeros(model.n_verts, bool)
    vis[seen_prev] = True
    m_vis = markers[vis[markers]]
    nn, ok = nearest_within(body_prev.vertices[m_vis], prev_pts, params.max_corr_m)
    limits = load_joint_limits()  # the default table IK and refinement read (once per frame, not per solve)
    pose1, trans1 = _ik(model, body_prev.vertices[m_vis[ok]] + flow[nn[ok]], m_vis[ok], start_pose, betas,
                        start_trans, params, limits)
    cands.append((pose1, trans1))
    scores.append(_score(model, score_pts, pose1, betas, trans1, fs, posed))
    best = int(np.argmin(scores))
    pose1, trans1 = cands[best]

    # 3. fine NRICP of the posed sub-body onto M_t (no landmarks); fine_steps 0: neither it nor step 4
    pose2, trans2 = pose1, trans1
    if params.fine_steps > 0:
        body1, seen1 = posed(pose1, trans1)
        sub_mesh = Mesh(body1.vertices[sub.ids], sub.faces, vertex_normals=body1.vertex_normals[sub.ids])
        fitted, _ = nricp(sub_mesh, cloud, None,
                          NricpParams(n_steps=params.fine_steps, iters_per_step=params.fine_iters,
                                      beta_start=0.0, beta_end=0.0, max_distance_m=params.max_corr_m))

        # 4. IK again: visible sub-body vertices to their NRICP positions
        vis1 = np.zeros(model.n_verts, bool)
        vis1[seen1] = True
        keep = vis1[sub.ids] & (np.linalg.norm(fitted - sub_mesh.vertices, axis=1) > 0)
        pose2, trans2 = _ik(model, fitted[keep], sub.ids[keep], pose1, betas, trans1, params, limits)
        score2 = _score(model, score_pts, pose2, betas, trans2, fs, posed)
        if score2 > scores[best]:
            pose2, trans2 = pose1, trans1

    # 5. refinement of pose (and shape) against M_t with the temporal term
    pose3, betas3, trans3 = _refine(model, pts, pose2, betas, trans2, pose0, params,
                                    iters=params.refine_iters, shape=params.refine_shape,
                                    max_pair_m=params.refine_max_pair_m, view=view, fs_ids=fs_ids, limits=limits,
                                    rel_tol=params.refine_rel_tol)
    body3, joints3 = posed_mesh(model, pose3, betas3, trans3)
    seen3 = visible_ids(body3, closed=model.closed_surface)
    residual = fit_residual(pts, body3.vertices[seen3])
    typical = float(np.median(history)) if len(history) else residual
    if residual > max(params.flag_factor * typical, params.flag_floor_m):
        return _predicted(model, prev, cloud_prev, cloud, history, residual)
    history = np.r_[history, residual][-HISTORY:]
    velocity = np.r_[pose3 - pose0, trans3 - trans0]
    return _state(pose3, betas3, trans3, joints3, residual, history, False, len(pts), velocity, visible=seen3,
                  step=_next_step(prev))


def _predicted(model: BodyModel, prev: dict, cloud_prev: Mesh, cloud: Mesh, history: np.ndarray,
               residual: float = float("nan")) -> dict:
    """The flagged state: the previous pose, moved by the shift of the clouds' centroids."""
    shift = np.zeros(3)
    if len(cloud.vertices) and len(cloud_prev.vertices):
        shift = np.mean(cloud.vertices, axis=0) - np.mean(cloud_prev.vertices, axis=0)
    trans = np.asarray(prev["trans"], np.float64) + shift
    out = model.forward(prev["pose"], prev["betas"], trans)
    r = residual if np.isfinite(residual) else float(np.median(history)) if len(history) else 0.0
    return _state(prev["pose"], prev["betas"], trans, out.joints[0], r, history, True, len(cloud.vertices),
                  step=_next_step(prev))


def heading_words(margin: float) -> str:
    """``heading_margin`` in words: "fits 0.3 % worse" (margin 1.003), "fits 17.0 % better" (0.83)."""
    return f"fits {abs(100.0 * (margin - 1.0)):.1f} % {'worse' if margin >= 1.0 else 'better'}"


def _init_fs_ids(model: BodyModel, params: TrackParams, view: DepthView | None) -> np.ndarray | None:
    """The vertices frame 0's automatic fits test for free space (``free_space_init_skip``
    left out), or None without a depth view; made once per frame (a decimation, ~35 ms)."""
    return None if view is None else _free_space_ids(model, params, skip_names=params.free_space_init_skip)


def _init_refine(model: BodyModel, pts: np.ndarray, pose, betas, trans, params: TrackParams,
                 view: DepthView | None, fs_ids: np.ndarray | None) -> tuple:
    """One of frame 0's automatic fits: pose and shape to convergence, with the frame-0
    free-space term (``free_space_init_weight``, no cap). Returns pose, betas, trans."""
    return _refine(model, pts, pose, betas, trans, None, params, iters=params.init_refine_iters, shape=True,
                   max_pair_m=params.init_max_pair_m, view=view, fs_ids=fs_ids,
                   fs_weight=params.free_space_init_weight, fs_max_m=float("inf"))


def _initial_limbs(model: BodyModel, pts: np.ndarray, pose, betas, trans, params: TrackParams,
                   view: DepthView | None = None, fs_ids: np.ndarray | None = None, camera: Camera | None = None
                   ) -> tuple:
    """Frame 0 without markers, from one of init's finalists: refined, each limb re-aimed
    where that fits clearly better, and a limb hidden behind the body mirrored. ``fs_ids``:
    :func:`_init_fs_ids` (made here when None and there is a view). ``camera``: the
    frame's, for the two-sided residual (default: the view's; body parts outside the image
    say nothing).

    Returns pose (72,), betas (10,), trans (3,) and the two-sided residual (m)."""
    return _initial_limbs_and_runner_up(model, pts, pose, betas, trans, params, view, fs_ids, camera)[0]


def _initial_limbs_and_runner_up(model: BodyModel, pts: np.ndarray, pose, betas, trans, params: TrackParams,
                                 view: DepthView | None = None, fs_ids: np.ndarray | None = None,
                                 camera: Camera | None = None) -> tuple:
    """:func:`_initial_limbs`' fit, and its runner-up: the refined limb hypothesis ranked
    second in the last round that re-aimed a limb, or the best one of a round that did not
    (it fitted, but not clearly better), as (pose, betas, trans, two-sided residual); None
    without hypotheses."""
    if fs_ids is None:
        fs_ids = _init_fs_ids(model, params, view)
    if camera is None and view is not None:
        camera = view.camera

    def full(p, b, t):
        return _init_refine(model, pts, p, b, t, params, view, fs_ids)

    pose, betas, trans = full(pose, betas, trans)
    # a start stance outside the hypotheses (a raised arm, a step, a kick): re-aim each
    # limb where that fits better, refine again, keep it when the two-sided residual falls
    # clearly
    score = track_init.two_sided_residual(model, pts, pose, betas, trans, camera)
    runner_up = None
    for _ in range(params.init_limb_rounds):
        hyps = track_init.limb_hypotheses(model, pts, pose, betas, trans, params.init_limb_per_limb, camera=camera)
        if not hyps:
            break
        fits = [full(h, betas, trans) for h in hyps]
        scores = [track_init.two_sided_residual(model, pts, *c, camera) for c in fits]
        order = np.argsort(scores, kind="stable")
        k = int(order[0])
        if not scores[k] < params.init_limb_gain * score:
            if runner_up is None:  # it fitted, but not clearly better than the kept pose
                runner_up = (*fits[k], scores[k])
            break
        if len(order) > 1:
            runner_up = (*fits[int(order[1])], scores[int(order[1])])
        (pose, betas, trans), score = fits[k], scores[k]
    # a limb hidden behind the body (side-on) takes its seen twin's mirror image, kept
    # when the points do not say otherwise (the refined two-sided residual rises by at
    # most init_mirror_tolerance)
    mirror = track_init.mirror_hidden_limbs(model, pose, betas, trans)
    if not np.array_equal(mirror, pose):
        cand = full(mirror, betas, trans)
        cand_score = track_init.two_sided_residual(model, pts, *cand, camera)
        if cand_score <= params.init_mirror_tolerance * score:
            (pose, betas, trans), score = cand, cand_score
    return (pose, betas, trans, score), runner_up


def _shape_restarts(model: BodyModel, pts: np.ndarray, pose, betas, trans, params: TrackParams,
                    view: DepthView | None = None, fs_ids: np.ndarray | None = None) -> tuple:
    """Frame 0's kept fit refitted from ``init_shape_restarts`` starts whose betas are the
    kept ones plus seeded normal noise (``init_shape_restart_sd``), each kept when it lowers
    what the fit minimises (the data residual with the free-space term, ``_score``): one
    view's shape fit stops in a local minimum that the sensor noise picks. ``fs_ids``:
    :func:`_init_fs_ids` (made here when None and there is a view). Returns pose (72,),
    betas (10,), trans (3,)."""
    if params.init_shape_restarts <= 0:
        return pose, betas, trans
    if fs_ids is None:
        fs_ids = _init_fs_ids(model, params, view)
    fs = None if view is None else _FreeSpaceScore(
        view, fs_ids, replace(params, free_space_weight=params.free_space_init_weight, free_space_max_m=float("inf")))
    own = _score(model, pts, pose, betas, trans, fs)
    rng = np.random.default_rng(params.init_shape_seed)
    for _ in range(params.init_shape_restarts):
        start = np.asarray(betas, np.float64) + params.init_shape_restart_sd * rng.standard_normal(len(betas))
        cand = _init_refine(model, pts, pose, start, trans, params, view, fs_ids)
        cand_own = _score(model, pts, *cand, fs)
        if cand_own < own:
            (pose, betas, trans), own = cand, cand_own
    return pose, betas, trans


def initial_frame(model: BodyModel, cloud: Mesh, markers: dict | None, frame: int, params: TrackParams,
                  view: DepthView | None = None, camera: Camera | None = None) -> dict:
    """State of the first frame: from markers.json when it is for this frame, else automatic.

    Automatic: the finalists of ``init.automatic_finalists`` (the facing and the turned-away
    fit, or one at another heading) through :func:`_initial_limbs`; with ``init_pick_final``
    and a ``view`` the one that ends with the lower two-sided residual is kept, else the
    best finalist; then its shape is refitted from perturbed starts (:func:`_shape_restarts`).
    The state's ``heading_margin`` is the other finalist's two-sided residual over the
    kept one's (the other told heading's, or the kept side-on heading's turned round): near
    1 the single view hardly tells front from back, and the log and the report say so; NaN
    with markers.json, with a told ``init_heading``, or when both fits end facing the same
    way (one basin: no rival heading). ``view`` (the frame's
    DepthView) turns on the free-space term in the automatic fits. ``camera`` (the frame's;
    default the view's): the automatic fits are compared without the body parts that fall
    outside its image (a subject standing close, cut off by the image border).
    """
    if markers is None or int(markers.get("frame", 0)) != frame:
        return automatic_candidates(model, cloud, frame, params, view, camera)[0][1]
    pts = np.asarray(cloud.vertices, np.float64)
    pose, betas, trans = track_init.from_markers(model, markers["joints"], SMPL_JOINTS,
                                                 params.markers_sd_m if params.markers_shape else None)
    pose, betas, trans = _refine(model, pts, pose, betas, trans, None, params,
                                 iters=params.init_refine_iters, shape=True, max_pair_m=params.init_max_pair_m)
    return _frame0_state(model, pts, pose, betas, trans, float("nan"))


def _frame0_state(model: BodyModel, pts: np.ndarray, pose, betas, trans, margin: float) -> dict:
    """A first frame's state: the fit's residual on the cloud ``pts`` (P, 3) and ``margin``."""
    body, joints = posed_mesh(model, pose, betas, trans)
    seen = visible_ids(body, closed=model.closed_surface)
    residual = fit_residual(pts, body.vertices[seen])
    return _state(pose, betas, trans, joints, residual, [residual], False, len(pts), heading_margin=margin,
                  visible=seen)


KEPT, OTHER_HEADING, LIMB_RUNNER_UP = 0, 1, 2  # what a frame-0 candidate is (automatic_candidates)
CANDIDATE_WORDS = {KEPT: "fit", OTHER_HEADING: "other told heading", LIMB_RUNNER_UP: "limb runner-up"}


def automatic_candidates(model: BodyModel, cloud: Mesh, frame: int, params: TrackParams,
                         view: DepthView | None = None, camera: Camera | None = None,
                         rivals: bool = False) -> list[tuple[int, dict]]:
    """Frame 0's automatic fit (:func:`initial_frame` without markers) first, as (KEPT, state);
    with ``rivals``, then (OTHER_HEADING, state) the other finalist's fit (the other told
    heading's, or the side-on heading's turned round) after its limb search, and (LIMB_RUNNER_UP, state) the limb search's runner-up
    (:func:`_initial_limbs_and_runner_up`), when there are such, each after its own shape
    restarts. Each state's ``heading_margin`` is the other finalist's two-sided residual
    over its own (NaN as :func:`initial_frame` says)."""
    if camera is None and view is not None:
        camera = view.camera
    pts = np.asarray(cloud.vertices, np.float64)
    finalists = track_init.automatic_finalists(model, pts, refine_iters=params.init_screen_iters,
                                               max_pair_m=params.init_max_pair_m, heading=params.init_heading,
                                               camera=camera)
    # init_pick_final: the heading whose fit ends lower after the limb search. Without the
    # free-space term that chose pjump (facing the camera, a crouch) turned away (H50 22.4 ->
    # 33.2 mm over 60 frames); with it both pjump and pdance get their true heading
    # (docs/tracking.md)
    fs_ids = _init_fs_ids(model, params, view)
    fits = [_initial_limbs_and_runner_up(model, pts, *f, params, view, fs_ids, camera) for f in finalists]
    if params.init_pick_final and view is not None and len(fits) > 1 and fits[1][0][3] < fits[0][0][3]:
        fits = fits[::-1]

    def margin_of(fit: tuple, other: tuple | None) -> float:
        # the two fits still face opposite ways (they may also end in one basin: no rival)
        if other is None or facing(fit[0]) @ facing(other[0]) >= 0:
            return float("nan")
        return float(other[3] / fit[3]) if fit[3] > 0 else float("inf")

    kept, other = fits[0][0], fits[1][0] if len(fits) > 1 else None
    margin = margin_of(kept, other)
    if margin < params.heading_warn_margin:
        side_on = heading_kind(kept[0]) == "side-on"
        log.warning("frame %d: heading uncertain: turned the other way round, the body %s; front and "
                    "back may be swapped (%s settles it)", frame, heading_words(margin),
                    "a markers.json for this frame" if side_on else
                    "track.init_heading 'facing' or 'away', or a markers.json for this frame,")
    out = [(KEPT, kept, margin)]
    if rivals and other is not None:
        out.append((OTHER_HEADING, other, margin_of(other, kept)))
    if rivals and fits[0][1] is not None:
        out.append((LIMB_RUNNER_UP, fits[0][1], margin_of(fits[0][1], other)))
    # the heading is decided (and its margin measured) before: restarts of the shape
    # could make a wrong heading's fit the better one (a back view fitted facing)
    return [(kind, _frame0_state(model, pts, *_shape_restarts(model, pts, *fit[:3], params, view, fs_ids), m))
            for kind, fit, m in out]


def start_clouds(cloud: Mesh, full: Mesh | None, counts: tuple[int, ...]) -> list[Mesh]:
    """Frame 0's subsampled cloud, then its full mesh decimated to each of ``counts``
    vertices (as triangulate makes ``mesh_sub``): the same surface, sampled differently."""
    out = [cloud]
    if full is not None and len(full.faces):
        for n in counts:
            v, f, nrm = subsample_mesh(full.vertices, full.faces, n)
            out.append(Mesh(v, f, vertex_normals=nrm))
    return out


def initial_frame_ahead(model: BodyModel, starts: list[Mesh], clouds: list[Mesh], aligned: list,
                        views: list, frame: int, params: TrackParams, camera: Camera | None = None,
                        rig: Rig | None = None) -> dict:
    """Frame 0 without markers, judged by the frames after it.

    Each of ``starts`` (:func:`start_clouds`: frame 0's cloud first) gets its automatic fit
    and, with ``init_lookahead_rivals``, its rivals (:func:`automatic_candidates`); each
    distinct candidate is tracked over ``clouds[1:]`` by :func:`track_frame` (``aligned[t]``,
    ``views[t]`` as the chain gets them at frame t), and the one whose tracked frames have
    the lowest mean residual is kept (another than ``starts[0]``'s own fit only when under
    ``init_lookahead_gain`` x its mean residual). A fit that fell in the wrong basin (a limb
    or the head turned where one view cannot tell) explains frame 0 about as well as the
    right one, but fits worse as the subject moves.

    Parameters
    ----------
    starts : Meshes, the clouds the candidates are fitted to (camera frame, metres)
    clouds : frames 0..K's subsampled clouds (``clouds[0]``: the one the chain goes on from)
    aligned : frames 0..K's ``align`` results (element 0 unused)
    views : frames 0..K's DepthViews or None (``views[0]`` for the frame-0 fits)

    Returns
    -------
    the kept candidate's state, its residual measured on ``clouds[0]``, plus
    ``init_lookahead_m`` (C,) each candidate's mean residual over the frames ahead (metres),
    ``init_lookahead_from`` (C,) int64 the start it was fitted from, ``init_lookahead_kind``
    (C,) int64 what it is (KEPT, OTHER_HEADING, LIMB_RUNNER_UP), and ``init_start`` () int64
    the kept candidate's index (0: start 0's own fit)
    """
    fits, of_cand, froms, kinds = [], [], [], []
    for i, cloud in enumerate(starts):
        for kind, st in automatic_candidates(model, cloud, frame, params, views[0], camera,
                                             rivals=params.init_lookahead_rivals):
            froms.append(i)
            kinds.append(kind)
            same = [j for j, o in enumerate(fits) if np.array_equal(o["pose"], st["pose"])
                    and np.array_equal(o["betas"], st["betas"]) and np.array_equal(o["trans"], st["trans"])]
            if same:
                of_cand.append(same[0])
                continue
            of_cand.append(len(fits))
            fits.append(st)
    rig = rig_for(model, params.sub_body_vertices, params.markers_per_bone, rig)  # once for all look-aheads
    ahead = []
    for st in fits:
        prev, res = st, []
        for t in range(1, len(clouds)):
            prev = track_frame(model, prev, clouds[t - 1], clouds[t], aligned[t], params, views[t], rig=rig)
            res.append(float(prev["residual_m"]))
        ahead.append(float(np.mean(res)) if res else 0.0)
    per_cand = np.array([ahead[i] for i in of_cand], np.float64)
    k = int(np.argmin(per_cand))
    if not per_cand[k] < params.init_lookahead_gain * per_cand[0]:
        k = 0
    st = fits[of_cand[k]]
    pts = np.asarray(clouds[0].vertices, np.float64)
    state = _frame0_state(model, pts, st["pose"], st["betas"], st["trans"], float(st["heading_margin"]))
    if len(per_cand) > 1:
        log.info("frame %d: %d candidates from %d starts tracked %d frames ahead, mean residual %s mm; kept %d "
                 "(start %d's %s)", frame, len(per_cand), len(starts), len(clouds) - 1,
                 " / ".join(f"{1e3 * r:.2f}" for r in per_cand), k, froms[k], CANDIDATE_WORDS[kinds[k]])
    return {**state, "init_lookahead_m": per_cand, "init_lookahead_from": np.asarray(froms, np.int64),
            "init_lookahead_kind": np.asarray(kinds, np.int64), "init_start": np.asarray(k, np.int64)}


def run(params: TrackParams, *, model: dict, markers: dict | None, cloud: Mesh, cloud_prev: Mesh | None,
        aligned: dict | None, state_prev: dict | None, frame: int, depth: dict | None = None,
        meta: dict | None = None, mesh_head: list | None = None, cloud_head: list | None = None,
        aligned_head: list | None = None, depth_head: list | None = None, rig: dict | None = None) -> dict:
    """Runner entry point (scope chain): the state and posed body of this frame.

    ``cloud`` is this frame's subsampled point-cloud mesh, ``cloud_prev`` and ``state_prev``
    the previous frame's (wired ``@prev``; None at the first frame of the run); ``depth``
    ({"depth_mm": (H, W)}, the mask applied and triangulate's leftovers dropped) and
    ``meta`` ({"camera": ...}) give the free-space term its image; the state carries
    ``depth["leftover_px"]`` (how many pixels triangulate dropped) when it is there.
    ``mesh_head``, ``cloud_head``, ``aligned_head``, ``depth_head`` (wired ``@head:K``: at the
    first frame the first frames' full meshes, clouds, alignments and depth images; None
    at the others): an automatic first frame is judged by the frames after it
    (:func:`initial_frame_ahead`, ``init_lookahead_frames``). ``rig``: the ``rig`` stage's
    arrays (:class:`stages.track.rig.Rig`), or None to make them here.
    """
    bm = BodyModel.from_arrays(model)
    made = None if rig is None else Rig.from_arrays(rig)
    view = None
    first = state_prev is None or cloud_prev is None
    weight = params.free_space_init_weight if first else params.free_space_weight
    if weight > 0 and depth is not None and meta is not None:
        view = depth_view(depth["depth_mm"], meta["camera"])
    if first and markers is not None and len(markers.get("joints", {})) < track_init.MIN_MARKER_JOINTS:
        # the contract's own example names two joints: too few to place and turn the body, so
        # they are set aside and the start is made as without markers.json
        log.warning("markers.json names %d joint(s) (%s); a start from markers needs at least %d: "
                    "the first frame is initialised automatically instead", len(markers.get("joints", {})),
                    ", ".join(sorted(markers.get("joints", {}))) or "none", track_init.MIN_MARKER_JOINTS)
        markers = None
    if first:
        camera = None if meta is None else Camera.from_meta(meta["camera"])
        k = min(params.init_lookahead_frames, len(cloud_head or ()) - 1, len(aligned_head or ()) - 1)
        automatic = markers is None or int(markers.get("frame", 0)) != frame
        if automatic and k > 0 and mesh_head and params.init_start_vertices:
            seen = params.free_space_weight > 0 and depth_head is not None and meta is not None
            views = [view] + [depth_view(depth_head[t]["depth_mm"], meta["camera"]) if seen else None
                              for t in range(1, k + 1)]
            starts = start_clouds(cloud, mesh_head[0], params.init_start_vertices)
            state = initial_frame_ahead(bm, starts, [cloud, *cloud_head[1:k + 1]], [aligned, *aligned_head[1:k + 1]],
                                        views, frame, params, camera, made)
        else:
            state = initial_frame(bm, cloud, markers, frame, params, view, camera)
    else:
        state = track_frame(bm, state_prev, cloud_prev, cloud, aligned, params, view, rig=made)
        if bool(state["flagged"]):  # said as it happens (and in the run's warnings); the report lists them too
            n = int(state["n_points"])
            log.warning("frame %d flagged lost: %s; tracking goes on from the prediction", frame,
                        f"{n} points (at least {params.min_points} needed)" if n < params.min_points
                        else "the fit's residual is far above this sequence's typical one")
    if depth is not None and "leftover_px" in depth:  # what triangulate dropped (for the report)
        state = {**state, "leftover_px": np.asarray(int(np.asarray(depth["leftover_px"])), np.int64)}
    body, _ = posed_mesh(bm, state["pose"], state["betas"], state["trans"])
    return {"state": state, "body": Mesh(body.vertices, body.faces)}


STAGE = StageDef(
    name="track",
    fn=run,
    scope="chain",
    inputs=("model", "markers", "cloud", "cloud_prev", "aligned", "state_prev", "depth", "meta", "mesh_head",
            "cloud_head", "aligned_head", "depth_head", "rig"),
    outputs={"state": Output("arrays"), "body": Output("mesh")},
    params=TrackParams,
    libraries=("numpy", "scipy", "fast-simplification", "pykdtree", "qdldl", "open3d"),
    doc="per-frame chain: NRICP alignment, coarse IK, fine NRICP, IK, refinement (section 4)",
)
