"""Initialisation of the first frame: from markers.json (the paper's manual step), or by itself.

Frames: camera frame, metres, OpenCV axes (x right, y down, z forward). The body model's
canonical frame has Y up, X towards the subject's left, Z towards the subject's front.
``R_cam_from_model`` below is the root rotation that places the model in the camera frame.

Automatic initialisation assumes what the product's users are told: the subject starts
standing, in a T pose, an A pose, with the arms down or raised, with the camera roughly upright
(its -y axis is up within about 20 degrees). The subject may face any way about the
vertical: it tries every heading in 45-degree steps with each arm hypothesis, fits each
very briefly (pose, shape and translation, with the refinement energy against the
frame's points), fits the few best-scoring ones further, and keeps the one with the
lowest two-sided residual. A limb search (``limb_search``, run by the chain after the
fit) then re-aims arms and legs that start outside these hypotheses, and a limb hidden
behind the body (side-on) takes its seen twin's mirror image (``mirror_hidden_limbs``).
A heading other than facing or away comes with its mirror image turned the other way
round (``automatic_finalists``), and the chain chooses between those two as it chooses
between facing and away.
"""

from __future__ import annotations

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from stages.body.limits import JointLimits, load_joint_limits
from stages.body.model import MODEL_FORWARD, BodyModel, facing
from stages.seq.camera import Camera
from stages.track.bodyfit import FIT_CAP_M, SubBody, fit_residual, in_view, make_sub_body, posed_mesh, visible_ids
from stages.track.ik import IKParams, solve_ik
from stages.track.meshops import face_normals, vertex_normals_batch, visible_vertex_masks
from stages.track.refine import RefineParams, refine

# The model faces the camera: subject's left -> camera +x, up -> camera -y, front -> camera -z.
R_CAM_FROM_MODEL_FACING = np.diag([1.0, -1.0, -1.0])
# Turned away: subject's left -> camera -x, up -> camera -y, front -> camera +z.
R_CAM_FROM_MODEL_AWAY = np.diag([-1.0, -1.0, 1.0])
# Arm hypotheses: shoulder abduction lowered from the model's rest pose (the T pose), degrees;
# -60: both arms raised 60 degrees above level (without it a start with the arms up was fitted
# with them folded in front of the body, 243 mm mean joint error)
ARM_DROPS_DEG = (-60.0, 0.0, 45.0, 80.0)
# Heading hypotheses: the subject turned about its vertical axis from facing the camera, degrees.
# 0 is R_CAM_FROM_MODEL_FACING and 180 is R_CAM_FROM_MODEL_AWAY; the brief fits correct the
# rest (within about 30 degrees, measured: the 45-degree grid leaves at most 22.5).
TOLD_HEADINGS_DEG = (0.0, 180.0)  # facing the camera or turned away: what users are told
OTHER_HEADINGS_DEG = (45.0, 90.0, 135.0, 225.0, 270.0, 315.0)
# what a user can tell the automatic start instead (TrackParams.init_heading): heading degrees
HEADING_CHOICES = {"auto": None, "facing": 0.0, "away": 180.0}
SCREEN_ITERS = 3  # iterations of the first, very brief fit of every other heading
SCREEN_KEEP = 4  # hypotheses fitted further (``refine_iters``) after the screen
FINAL_KEEP = 2  # of those, fitted to convergence (FINAL_ITERS) before the choice
FINAL_ITERS = 30
OBLIQUE_MARGIN = 0.9  # another heading wins only with a two-sided residual below this x the told one's (0.8 kept side-on starts facing the camera)
MIN_MARKER_JOINTS = 3  # markers.json joints that place and turn the body (from_markers)
MARKER_SD_M = 0.02  # from_markers: how far off a markers.json joint may be (metres), against the shape prior
# (the default of TrackParams.markers_sd_m, which says more)
BODY_HALF_DEPTH_M = 0.10  # start behind the points by this (the visible centroid is ~6 cm in front; 10 fitted better)
PLACE_ROUNDS = 10  # centre_in_view: rounds to settle in (which faces are in the image moves with the placement)
PLACE_APART_M = 0.02  # placements: the part in the image centred is a second start when this far from the first
# Limb search: (root joint, middle joint, pose component of the middle joint's bend, sign).
# Bends by the limits table's conventions: -y bends the left forearm forwards (+y the
# right), +x bends either knee backwards.
LIMBS = (("left_shoulder", "left_elbow", 1, -1.0), ("right_shoulder", "right_elbow", 1, 1.0),
         ("left_hip", "left_knee", 0, 1.0), ("right_hip", "right_knee", 0, 1.0))
LIMB_DIRECTIONS = 26  # upper-limb directions tried per limb (a Fibonacci sphere, minus those across the body)
ARM_BENDS_DEG = (0.0, 60.0, 110.0)
LEG_BENDS_DEG = (0.0, 45.0, 90.0)
# the finer grid of each limb's own hypotheses (limb_hypotheses)
FINE_LIMB_DIRECTIONS = 60
FINE_ARM_BENDS_DEG = (0.0, 40.0, 80.0, 120.0)
FINE_LEG_BENDS_DEG = (0.0, 30.0, 60.0, 90.0, 120.0)
SCORE_VERTICES = 1500  # the limb search scores a sub-body of about this many vertices
SCORE_BATCH = 64  # poses posed at once by the sub-body score
# Hidden limbs: (left chain, right chain) of joints mirrored as a whole
LIMB_CHAINS = ((("left_collar", "left_shoulder", "left_elbow", "left_wrist", "left_hand"),
                ("right_collar", "right_shoulder", "right_elbow", "right_wrist", "right_hand")),
               (("left_hip", "left_knee", "left_ankle", "left_foot"),
                ("right_hip", "right_knee", "right_ankle", "right_foot")))
# a limb whose upper and middle segment (the vertices moved most by its first two joints)
# have at most HIDDEN_FRACTION in view is hidden (side-on: 1-2 %, against 35-55 % when seen),
# when its twin's have at least SEEN_FRACTION
HIDDEN_FRACTION = 0.15
SEEN_FRACTION = 0.3


def r_cam_from_model(heading_deg: float) -> np.ndarray:
    """(3, 3) root rotation of a subject standing upright, turned ``heading_deg`` about its
    own vertical (model Y) from facing the camera (0: R_CAM_FROM_MODEL_FACING, 180:
    R_CAM_FROM_MODEL_AWAY)."""
    return R_CAM_FROM_MODEL_FACING @ Rotation.from_euler("y", heading_deg, degrees=True).as_matrix()


def _joint(model: BodyModel, name: str) -> int:
    return model.joint_names.index(name)


def arms_pose(model: BodyModel, drop_deg: float) -> np.ndarray:
    """(72,) pose with both arms lowered by ``drop_deg`` about the model's front (Z) axis."""
    pose = np.zeros(72)
    a = np.deg2rad(drop_deg)
    pose[3 * _joint(model, "left_shoulder") + 2] = -a
    pose[3 * _joint(model, "right_shoulder") + 2] = a
    return pose


def place(model: BodyModel, pose: np.ndarray, R_cam_from_model: np.ndarray, centroid: np.ndarray) -> tuple:
    """Root rotation and translation putting the model's surface centre behind the points' centroid.

    The centre is the area-weighted centroid of the body's surface (``surface_centroid``):
    the points of a depth frame sample the surface evenly, the default model's vertices do
    not (its head and hands hold about half of them), and their plain mean put a standing
    body about 10 cm too low. (Aligning the centroid of the visible surface as the camera
    samples it instead, each visible vertex weighted by its solid angle, was tried: worse
    on 3 of 13 synthetic starts, better on 2.)

    :func:`placements` adds a second start for a body the image cuts off.

    Returns pose (72,) with the root set, trans (3,), metres, camera frame.
    """
    return placements(model, pose, R_cam_from_model, centroid)[0]


def placements(model: BodyModel, pose: np.ndarray, R_cam_from_model: np.ndarray, centroid: np.ndarray,
               camera: Camera | None = None, min_apart_m: float = PLACE_APART_M) -> list[tuple]:
    """Where a hypothesis starts: [(pose (72,), trans (3,))], the whole surface's centre
    on the points (:func:`place` without a camera), then, with the frame's ``camera``
    and when it lies more than ``min_apart_m`` from that, the part in the image centred
    on them (:func:`centre_in_view`).

    When the image cuts the subject off on one side (a close camera aimed at the chest:
    the image ends at the waist), the points are of the upper body alone, and centring the
    whole body on them put the hips at the chest; the brief fits then drew the legs up into
    the picture (the real Kinect v1 frames of ../shared/data/kinect_v1: 8-32 % of the fitted
    body in the space the depth saw empty, docs/tracking.md). When it cuts the head and the
    feet alike (standing close, centred), the whole surface's centre is the better start
    as often: the fits of both are compared by their residual, as every hypothesis is.
    """
    pose = np.array(pose, np.float64)
    pose[:3] = Rotation.from_matrix(R_cam_from_model).as_rotvec()
    body = model.forward(pose, np.zeros(10), np.zeros(3)).vertices[0]
    target = np.asarray(centroid, np.float64) + np.array([0.0, 0.0, BODY_HALF_DEPTH_M])
    whole = target - surface_centroid(body, model.faces)
    out = [(pose, whole)]
    if camera is not None:
        seen = centre_in_view(body, model.faces, target, whole, camera)
        if seen is not None and np.isfinite(seen).all() and np.linalg.norm(seen - whole) > min_apart_m:
            out.append((pose.copy(), seen))
    return out


def centre_in_view(vertices: np.ndarray, faces: np.ndarray, target: np.ndarray, trans: np.ndarray,
                   camera: Camera, max_rounds: int = PLACE_ROUNDS, tol_m: float = 1e-3) -> np.ndarray | None:
    """(3,) translation that puts the area-weighted centroid of the mesh's faces inside the
    image (``bodyfit.in_view`` of each face's centroid, once translated) on ``target``, or
    None when there is none to be had.

    Which faces are in the image depends on the translation, so it is found by rounds:
    from ``trans`` (the whole surface's centroid on ``target``), centre the faces in the
    image, then those of the new placement, until a round moves it less than ``tol_m``.
    ``vertices`` (N, 3) untranslated, camera frame, metres; ``target`` (3,). Returns
    ``trans`` itself when every face is in the image; None when none is (or those in it
    have no area), and when the rounds do not settle within ``max_rounds``: where the
    image holds little of the body (the legs alone) each round can move it about as far
    as the last, or two placements can alternate, and where the rounds stop then would be
    chance, not a placement.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    _, area = face_normals(v, f)
    centres = v[f].mean(axis=1)
    trans = np.asarray(trans, np.float64)
    for _ in range(max_rounds):
        seen = in_view(camera, centres + trans)
        if seen.all():
            return trans
        weight = float(area[seen].sum())
        if not weight > 0:
            return None
        new = target - (area[seen, None] * centres[seen]).sum(axis=0) / weight
        moved = float(np.linalg.norm(new - trans))
        trans = new
        if moved < tol_m:
            return trans
    return None


def surface_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(3,) area-weighted centroid of a mesh's surface, in the vertices' frame."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    _, area = face_normals(v, f)
    return (area[:, None] * v[f].mean(axis=1)).sum(axis=0) / area.sum()


def two_sided_residual(model: BodyModel, pts: np.ndarray, pose, betas, trans, camera: Camera | None = None) -> float:
    """Metres: mean distance of the points (P, 3) to the visible body plus that of the
    visible body vertices to the points (each capped at 0.5 m); camera frame. With the
    frame's ``camera`` (:class:`stages.seq.camera.Camera`), body vertices outside its image
    (:func:`stages.track.bodyfit.in_view`) are left out of the second term: no point can
    answer them, and a subject cut off by the image border would otherwise be fitted with
    its limbs pulled into the picture."""
    body, _ = posed_mesh(model, pose, betas, trans)
    vis = body.vertices[visible_ids(body, closed=model.closed_surface)]
    seen = vis if camera is None else vis[in_view(camera, vis)]
    back = fit_residual(seen, pts) if len(seen) else FIT_CAP_M  # none in view: the cap, as _SubBodyScore
    return fit_residual(pts, vis) + back


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def _rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 3) axis-angle vectors of the smallest rotations turning unit ``a`` (3,) onto each
    unit row of ``b`` (K, 3) (no twist about the bone)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    angle = np.arctan2(s, b @ a)
    # b = -a: any axis perpendicular to a
    fallback = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    axis = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], fallback / np.linalg.norm(fallback))
    return axis * angle[:, None]


def limb_candidates(model: BodyModel, pose: np.ndarray, betas: np.ndarray, limb: tuple,
                    limits: JointLimits, fine: bool = False) -> np.ndarray:
    """(K, 72) poses: ``pose`` with one limb re-aimed.

    The limb's root joint (shoulder or hip) turns its bone from the rest direction onto
    each of LIMB_DIRECTIONS directions of its parent's frame (those pointing across the
    body left out), and its middle joint (elbow or knee) takes each bend of
    ARM_BENDS_DEG / LEG_BENDS_DEG; every pose is clamped into the joint limits. ``fine``:
    FINE_LIMB_DIRECTIONS and FINE_ARM_BENDS_DEG / FINE_LEG_BENDS_DEG instead, each also with
    the limb's distal joints (wrist and hand, ankle and foot) at rest, since a refined fit
    can leave them twisted to suit the wrong limb placement.
    """
    root, mid, bend_axis, sign = limb
    r, m = model.joint_names.index(root), model.joint_names.index(mid)
    J = np.asarray(model.rest_joints(betas)).reshape(-1, 24, 3)[0]
    rest = (J[m] - J[r]) / np.linalg.norm(J[m] - J[r])
    dirs = _fibonacci_sphere(FINE_LIMB_DIRECTIONS if fine else LIMB_DIRECTIONS)
    dirs = dirs[dirs @ rest > -0.35]
    arm = "shoulder" in root
    bends = np.deg2rad((FINE_ARM_BENDS_DEG if arm else FINE_LEG_BENDS_DEG) if fine else
                       (ARM_BENDS_DEG if arm else LEG_BENDS_DEG))
    cand = np.repeat(np.asarray(pose, np.float64)[None], len(dirs) * len(bends), axis=0)
    cand[:, 3 * r:3 * r + 3] = np.repeat(_rotation_onto(rest, dirs), len(bends), axis=0)
    cand[:, 3 * m:3 * m + 3] = 0.0
    cand[:, 3 * m + bend_axis] = sign * np.tile(bends, len(dirs))
    if fine:
        side = root.split("_")[0]
        distal = [model.joint_names.index(f"{side}_{n}") for n in (("wrist", "hand") if arm else ("ankle", "foot"))]
        rested = cand.reshape(len(cand), 24, 3).copy()
        rested[:, distal] = 0.0
        cand = np.concatenate([cand, rested.reshape(len(cand), 72)])
    return limits.clamp(cand)


class _SubBodyScore:
    """Two-sided residual of many poses against one frame's points, on a sub-body (fast)."""

    def __init__(self, model: BodyModel, points: np.ndarray, sub: SubBody, camera: Camera | None = None) -> None:
        self.model, self.points, self.sub, self.camera = model, points, sub, camera
        self.tree = KDTree(points)

    def __call__(self, poses: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """(K,) metres: mean distance of the points to the visible sub-body plus that of the
        visible sub-body to the points (each capped at 0.5 m), for (K, 72) poses.

        The poses of a batch differ in a few joints, so what does not depend on the pose is
        computed once per batch: the vertices every pose puts in the same place and shows
        (``common``) are queried once, and a pose's other visible vertices are asked only
        for the points that may lie nearer to them than to the common ones (their bounding
        box says which). The same figures, bit for bit, as pose by pose."""
        poses = np.asarray(poses, np.float64).reshape(-1, 72)
        out = np.full(len(poses), np.inf)
        n = len(self.sub.ids)
        for start in range(0, len(poses), SCORE_BATCH):  # posed in batches: bounded memory
            verts = self.model.forward(poses[start:start + SCORE_BATCH], betas, trans, vertex_ids=self.sub.ids).vertices
            masks = visible_vertex_masks(verts, self.sub.faces, vertex_normals_batch(verts, self.sub.faces))
            # the points' nearest visible vertex (fit_residual): the nearer of the nearest among
            # the vertices every pose of the batch shows in the same place (one query) and the
            # nearest among the pose's others
            common = np.all(verts == verts[:1], axis=(0, 2)) & masks.all(axis=0)
            to_common = (KDTree(verts[0][common]).query(self.points, k=1)[0] if common.any()
                         else np.full(len(self.points), np.inf))
            to_common = np.minimum(to_common, FIT_CAP_M)
            # the visible vertices to the points (two_sided_residual's back term), per vertex
            back_d, seen_v = np.empty(n), np.ones(n, bool)
            back_d[common] = self.tree.query(verts[0][common], k=1)[0]
            if self.camera is not None:
                seen_v[common] = in_view(self.camera, verts[0][common])
            for k, (v, mask) in enumerate(zip(verts, masks), start):
                if not mask.any():
                    continue
                extra = mask & ~common
                if extra.any():
                    ve = v[extra]
                    back_d[extra] = self.tree.query(ve, k=1)[0]
                    if self.camera is not None:
                        seen_v[extra] = in_view(self.camera, ve)
                seen = mask & seen_v  # in index order, as vis[in_view(camera, vis)] takes them
                back = float(np.minimum(back_d[seen], FIT_CAP_M).mean()) if seen.any() else FIT_CAP_M
                d = to_common
                if extra.any():
                    # a point no nearer to the extra vertices' box than to a common vertex
                    # (or than the cap) keeps its distance
                    lo, hi = ve.min(axis=0), ve.max(axis=0)
                    gap = np.linalg.norm(np.maximum(np.maximum(lo - self.points, self.points - hi), 0.0), axis=1)
                    ask = np.flatnonzero(gap < to_common + 1e-9)  # 1e-9: rounding
                    if len(ask):
                        d = to_common.copy()
                        d[ask] = np.minimum(d[ask], KDTree(ve).query(self.points[ask], k=1,
                                                                     distance_upper_bound=FIT_CAP_M)[0])
                out[k] = float(np.mean(d)) + back  # fit_residual(self.points, vis)
        return out


def limb_search(model: BodyModel, points: np.ndarray, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray,
                limits: JointLimits | None = None, score: _SubBodyScore | None = None,
                camera: Camera | None = None) -> np.ndarray:
    """Re-aim each arm and leg in turn where that fits the points better: (72,) pose.

    For a start stance outside the hypotheses (a raised arm, a step, a kick), the brief
    fits pair points with the nearest body part only, so a limb far from where the
    hypothesis put it is never pulled there. Here each limb in turn takes the candidate of
    :func:`limb_candidates` with the lowest two-sided residual on a sub-body, when that is
    below the current pose's; the limbs go in the order of what each alone would gain
    from the start pose. ``points`` (P, 3), camera frame, metres. The result lies within
    the joint limits. ``score``: a sub-body score of these points to reuse (made here when
    None, with ``camera`` as :func:`two_sided_residual` takes it).
    """
    lim = limits if limits is not None else load_joint_limits()
    if score is None:
        score = _SubBodyScore(model, np.asarray(points, np.float64), make_sub_body(model, SCORE_VERTICES), camera)
    best = lim.clamp(pose)
    current = score(best[None], betas, trans)[0]
    # the limb that gains most first: a limb re-aimed first takes the points it can reach,
    # so a left leg tried first would cross over to a kicking right leg's points
    start = best
    first = [(c, score(c, betas, trans)) for c in (limb_candidates(model, start, betas, limb, lim) for limb in LIMBS)]
    gains = [current - s.min() for _, s in first]
    for i in np.argsort(gains)[::-1]:
        if gains[i] <= 0:
            break
        cand, s = first[i]
        if best is not start:  # another limb moved since: score this one's candidates again
            cand = limb_candidates(model, best, betas, LIMBS[i], lim)
            s = score(cand, betas, trans)
        k = int(np.argmin(s))
        if s[k] < current:
            best, current = cand[k], s[k]
    return best


def limb_hypotheses(model: BodyModel, points: np.ndarray, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray,
                    per_limb: int, limits: JointLimits | None = None, camera: Camera | None = None
                    ) -> list[np.ndarray]:
    """Poses for the caller to refine and judge, each (72,), within the joint limits.

    First :func:`limb_search`'s (every limb re-aimed greedily by the sub-body score), then,
    for each arm and leg alone, its ``per_limb`` best candidates of :func:`limb_candidates`
    that score below ``pose`` on the sub-body. The sub-body score of an unrefined candidate
    misjudges what refinement makes of it (a candidate near the truth scores worse than a
    wrong limb that refinement has settled), so the caller judges them all after refining:
    a leg folded onto its twin's points is found here although no greedy step takes it.
    Poses equal to ``pose`` are left out; the list may be empty. ``points`` (P, 3), camera
    frame, metres; ``camera`` as :func:`two_sided_residual` takes it.
    """
    lim = limits if limits is not None else load_joint_limits()
    score = _SubBodyScore(model, np.asarray(points, np.float64), make_sub_body(model, SCORE_VERTICES), camera)
    start = lim.clamp(pose)
    out = []
    greedy = limb_search(model, points, pose, betas, trans, lim, score)
    if not np.array_equal(greedy, np.asarray(pose, np.float64)):
        out.append(greedy)
    if per_limb <= 0:
        return out
    current = score(start[None], betas, trans)[0]
    for limb in LIMBS:
        cand = limb_candidates(model, start, betas, limb, lim, fine=True)
        s = score(cand, betas, trans)
        for k in np.argsort(s, kind="stable")[:per_limb]:
            if s[k] < current and not any(np.array_equal(cand[k], o) for o in out):
                out.append(cand[k])
    return out


def mirrored(pose: np.ndarray, joints: list[int]) -> np.ndarray:
    """(72,) axis-angle components of ``joints`` reflected through the model's sagittal
    (YZ) plane: (x, y, z) -> (x, -y, -z), as the joint-limits table mirrors sides."""
    p = np.asarray(pose, np.float64).reshape(24, 3)[joints]
    return (p * np.array([1.0, -1.0, -1.0])).reshape(-1)


def mirror_hidden_limbs(model: BodyModel, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(72,) pose with each hidden arm or leg set to the mirror image of its seen twin.

    Seen side-on, the far arm (or leg) is behind the body: no point says where it is, and
    the fits leave it wherever a hypothesis or a stray pair put it (a side-on A pose ended
    with the far hand 0.75 m off, at the thigh). The subject starts standing (T pose, A
    pose, arms down: symmetric stances), so a limb whose upper and middle segment have at
    most HIDDEN_FRACTION in view, while its twin's have at least SEEN_FRACTION, takes the
    twin's mirrored rotations (:func:`mirrored`; the chain from the collar or hip down, so
    relative to the torso). The caller refines the result and keeps it only if the points
    agree (``chain.initial_frame``): with the torso fitted slightly turned, the exact mirror
    image would show beside the body. Returns the input values when no limb is hidden.
    """
    out = np.array(pose, np.float64)
    owner = np.argmax(np.asarray(model.weights), axis=1)  # (V,) the joint that moves each vertex most
    body, _ = posed_mesh(model, out, betas, trans)
    seen = np.zeros(model.n_verts, bool)
    seen[visible_ids(body, closed=model.closed_surface)] = True
    for left, right in LIMB_CHAINS:
        ids = {side: [_joint(model, n) for n in chain] for side, chain in (("l", left), ("r", right))}
        # the upper and middle segment: the joints LIMBS names for the limb search
        upper = {side: [_joint(model, n) for limb in LIMBS for n in limb[:2] if _joint(model, n) in js]
                 for side, js in ids.items()}
        frac = {side: float(seen[np.isin(owner, upper[side])].mean()) for side in ids}
        for hidden, shown in (("l", "r"), ("r", "l")):
            if frac[hidden] <= HIDDEN_FRACTION and frac[shown] >= SEEN_FRACTION:
                out.reshape(24, 3)[ids[hidden]] = mirrored(out, ids[shown]).reshape(-1, 3)
                break
    return out


def automatic_finalists(model: BodyModel, points: np.ndarray, refine_iters: int = 30,
                        max_pair_m: float = 0.1,
                        heading: str = "auto", camera: Camera | None = None
                        ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The converged fits among which a standing subject's start is chosen, best first.

    Either the facing and the turned-away fit (each the best arm hypothesis of its
    heading, fitted to convergence), or, when another heading fits clearly better than both
    (below OBLIQUE_MARGIN x their best two-sided residual), that one and its mirror image
    seen from the other side: the same search at its heading turned 180 degrees (a side-on
    view tells which way the subject faces no better than a frontal one tells front from
    back; without it bench/init.py's walk seen side-on started facing backwards, 249 mm
    mean joint error, 28 with it). Two are returned because the limb search can still
    reverse their order, and how close they end is what says whether the heading was
    plain (``chain.initial_frame``).

    Parameters
    ----------
    model : BodyModel
    points : (P, 3) float, the first frame's points, camera frame, metres
    refine_iters : iterations of the brief fit of each hypothesis
    max_pair_m : metres, farthest point-to-body pair the brief fits use (limbs held away from
        the hypothesis' limbs are pulled only by points within this distance)
    heading : "auto" (the search above), or "facing" / "away": the user's word for it, and
        then only that told heading is fitted (the one fit returned)
    camera : the frame's Camera, or None: the fits are compared by :func:`two_sided_residual`
        with it (body parts outside the image say nothing), and a hypothesis cut off by the
        image also starts from its part in the image centred on the points (:func:`placements`)

    Returns
    -------
    [(pose (72,), betas (10,), trans (3,)), ...]: two fits, best first (one with a told
    ``heading``)
    """
    if heading not in HEADING_CHOICES:
        raise ValueError(f"heading must be one of {sorted(HEADING_CHOICES)}, got {heading!r}")
    pts = np.asarray(points, np.float64)
    if len(pts) < 50:
        raise ValueError(f"automatic initialisation needs at least 50 points, got {len(pts)}")
    sample = pts[np.linspace(0, len(pts) - 1, min(len(pts), 1500)).astype(np.int64)]
    centroid = pts.mean(axis=0)

    def fit(pose, betas, trans, iters):
        res = refine(model, sample, pose, betas, trans,
                     RefineParams(max_iter=iters, n_outer=2, optimise_shape=True, gamma=0.0, max_pair_m=max_pair_m))
        return two_sided_residual(model, sample, res.pose, res.betas, res.trans, camera), res.pose, res.betas, res.trans

    def fit_all(headings, iters):
        out = []
        for heading in headings:
            for drop in ARM_DROPS_DEG:
                for kind, (pose, trans) in enumerate(placements(model, arms_pose(model, drop),
                                                                 r_cam_from_model(heading), centroid, camera)):
                    out.append(fit(pose, np.zeros(10), trans, iters) + (kind,))
        return out

    def heading_of(cand) -> float:
        # degrees: the fit's facing direction about the camera's vertical, as r_cam_from_model counts it
        f = facing(cand[1], MODEL_FORWARD)
        return float(np.degrees(np.arctan2(f[0], -f[2])))

    def best_converged(cands):
        # the best brief fit of each placement (the whole surface centred, the part in the
        # image centred) fitted to convergence, the better kept: after the brief fits one
        # placement's best can still score better and end worse
        best = [min((c for c in cands if c[-1] == k), key=lambda c: c[0]) for k in sorted({c[-1] for c in cands})]
        return min((fit(*c[1:4], FINAL_ITERS) for c in best), key=lambda c: c[0])

    # 1. what users are told: facing the camera or turned away, each arm hypothesis; the
    # best of each heading is fitted to convergence before the two are compared (after the
    # brief fits a mirror image can still score better than the right heading)
    told_deg = TOLD_HEADINGS_DEG if heading == "auto" else (HEADING_CHOICES[heading],)
    told = sorted((best_converged(fit_all((deg,), refine_iters)) for deg in told_deg), key=lambda c: c[0])
    if heading != "auto":
        return [told[0][1:]]
    # 2. any other heading, screened very briefly; the best few fitted further, two to convergence
    screened = fit_all(OTHER_HEADINGS_DEG, min(SCREEN_ITERS, refine_iters))
    order = np.argsort([c[0] for c in screened], kind="stable")[:SCREEN_KEEP]
    kept = sorted((fit(*screened[i][1:4], refine_iters) for i in order), key=lambda c: c[0])[:FINAL_KEEP]
    best_other = min((fit(*c[1:], FINAL_ITERS) for c in kept), key=lambda c: c[0])
    # 3. another heading only when it fits clearly better than the told ones, both converged
    # (a mirror image seen from the other side can fit nearly as well: the told poses get
    # the benefit of the doubt)
    if best_other[0] < OBLIQUE_MARGIN * told[0][0]:
        # its mirror image seen from the other side, the other way round, fitted alike: a
        # side-on view hardly says which way the subject faces, and the limb search and the
        # frames ahead judge the two as they judge facing and turned away
        turned = best_converged(fit_all((heading_of(best_other) + 180.0,), refine_iters))
        return [c[1:] for c in sorted((best_other, turned), key=lambda c: c[0])]
    return [c[1:] for c in told]


def automatic(model: BodyModel, points: np.ndarray, refine_iters: int = 30,
              max_pair_m: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose, betas and translation of a standing subject from its points alone: the best
    fit of :func:`automatic_finalists` (same parameters), before any limb is re-aimed.

    Returns
    -------
    pose (72,), betas (10,), trans (3,)
    """
    return automatic_finalists(model, points, refine_iters, max_pair_m)[0]


def from_markers(model: BodyModel, joints: dict, names: tuple[str, ...], shape_sd_m: float | None = MARKER_SD_M
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose, shape and translation from approximate 3D joint positions (markers.json).

    The joints fix the bones' lengths, so the shape is solved with the pose (IK on the
    joints, betas free under a unit-variance prior weighed against ``shape_sd_m`` metres of
    error per joint coordinate; 0: no prior; None: the mean shape held). With betas held at
    the mean shape, as before 25 Dec (thirty-eighth), a subject 1.90 m tall started at 1.69
    m, and the refinement after it, whose data term pairs points within 10 cm, never grew
    it (mean joint error 56 mm at frame 0, 68 mm over 30 frames).

    Parameters
    ----------
    joints : {SMPL joint name: [x, y, z]} camera frame, metres (any subset with at least
        the pelvis or two hips, plus a few more joints)
    names : the model's 24 joint names in order

    Returns
    -------
    pose (72,), betas (10,), trans (3,)
    """
    unknown = sorted(set(joints) - set(names))
    if unknown:
        raise ValueError(f"markers name unknown joints {unknown}; expected SMPL joint names")
    target = np.full((24, 3), np.nan)
    for name, xyz in joints.items():
        xyz = np.asarray(xyz, np.float64)
        if xyz.shape != (3,):
            raise ValueError(f"marker {name!r} must be [x, y, z], got {xyz.tolist()}")
        target[names.index(name)] = xyz
    known = ~np.isnan(target).any(axis=1)
    if known.sum() < MIN_MARKER_JOINTS:
        raise ValueError(f"markers need at least {MIN_MARKER_JOINTS} joints, got {int(known.sum())}")
    R = _orientation(target, names)
    centre = np.nanmean(target, axis=0)
    pose, trans = place(model, np.zeros(72), R, centre - np.array([0.0, 0.0, BODY_HALF_DEPTH_M]))
    # translate so that the known joints' centroid matches, then solve IK on the joints
    j0 = model.forward(pose, np.zeros(10), trans).joints[0]
    trans = trans + (np.nanmean(target[known], axis=0) - j0[known].mean(axis=0))
    res = solve_ik(model, np.zeros((0, 3)), np.zeros(0, np.int64), pose, np.zeros(10), trans,
                   IKParams(n_iter=50, solve_betas=shape_sd_m is not None, betas_prior_m=shape_sd_m or 0.0),
                   joints_target=target)
    return res.pose, res.betas, res.trans


def _orientation(target: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """R_cam_from_model from the left-right and up directions the markers show."""
    idx = {n: i for i, n in enumerate(names)}
    left = None
    for a, b in (("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"), ("left_collar", "right_collar")):
        if not np.isnan(target[[idx[a], idx[b]]]).any():
            left = target[idx[a]] - target[idx[b]]
            break
    up = np.array([0.0, -1.0, 0.0])
    for top in ("head", "neck", "spine3"):
        if not np.isnan(target[idx["pelvis"]]).any() and not np.isnan(target[idx[top]]).any():
            up = target[idx[top]] - target[idx["pelvis"]]
            break
    up = up / np.linalg.norm(up)
    if left is None:
        return R_CAM_FROM_MODEL_FACING
    left = left - up * (left @ up)
    left = left / np.linalg.norm(left)
    front = np.cross(left, up)
    return np.stack([left, up, front], axis=1)
