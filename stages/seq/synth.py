"""The ``synth`` generator stage: clothed Kinect v2 sequences with ground truth.

Two sources of motion, rendered from one viewpoint with Kinect v2 noise:

- the body model (the global ``body_model`` stage's arrays), posed by a procedural motion
  (``stages.seq.motion``) or a BVH file (``stages.seq.bvh``), dressed
  (``stages.seq.clothing``): ``gt`` is the clothed surface, ``gt_params`` the true
  parameters, ``markers`` the true frame-0 joints with noise;
- a mesh sequence in the ``../shared/data/meshseq`` npz layout (Y up), placed in front of
  the camera: ``gt`` is that sequence in the camera frame, no markers or parameters.

Everything is deterministic given ``seed``. ``python -m stages.seq.synth`` (see
``stages/seq/cli.py``) writes the same thing as a sequence directory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from runner.types import Mesh, StageDef
from stages.body.model import BodyModel
from stages.body.names import SMPL_JOINTS
from stages.seq.bvh import load_bvh_motion
from stages.seq.camera import Camera
from stages.seq.clothing import ClothingParams, animate, dress_rest
from stages.seq.ingest import OUTPUTS
from stages.seq.motion import PROCEDURAL, Motion, procedural
from stages.seq.noise import KinectNoise, floor_bleed, kinect_depth
from stages.seq.remesh import isotropic_map
from stages.seq.render import depth_to_mm, render_depth

# Model frame (Y up, X subject's left, Z subject's front) to camera frame (y down, z
# forward) for a subject facing the camera: a half turn about x.
R_CAM_FROM_MODEL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SynthParams:
    """What to synthesise (metres, degrees, frames).

    motion : a procedural motion name (``motion.PROCEDURAL``) or "bvh" (uses ``bvh``)
    kind : "motion" | "turntable" | "" (turntable when motion is "turntable")
    meshseq : path of a meshseq npz; when set, the body model is not used
    bvh, bvh_start, bvh_step : BVH file, first frame, frame stride (120 fps -> 30: 4)
    bvh_skip_reference : skip the BVH file's leading reference frames (a T pose and a blend
        into the motion, as the CMU "daz" clips open with); ``bvh_start`` then counts from
        the motion's first frame
    betas : body shape (empty = zeros)
    garment, cloth_seed : "none" | "shirt_trousers" | "dress", and the seed of its wrinkles
        (keep it, with betas, the same for every sequence of one subject)
    seed : depth noise and marker noise
    floor_bleed_px : the segmentation's bleed onto the floor around the feet, pixels wide
        (``noise.floor_bleed``; 0 = a clean segmentation); the floor is the lowest point
        of the ground truth over the sequence
    bystander_m, bystander_side_m : a second person standing this far behind the subject
        (metres; 0 = none) and this far to its right (camera x), as a segmentation by depth
        alone (a background cut at a fixed distance) keeps them: the subject's frame-0
        surface, still, rendered with its own noise draw and merged where the subject does
        not cover it, so the subject's own pixels are those of the frame without it. Not in
        ``gt``
    gt_edge_m : body-model subjects: ``gt`` is the clothed surface remeshed once, uniformly,
        at this edge length (``stages.seq.remesh``: its own vertices, fixed points of the
        surface, as a scan's or a registered mesh sequence's; 1.8 cm is pdance's spacing);
        0 = the clothed body model's own vertices (which the body model then matches
        vertex for vertex where there is no cloth). Mesh sequences keep their own vertices.
    """

    motion: str = "demo"
    n_frames: int = 60
    fps: float = 30.0
    seed: int = 0
    subject: str = "demo"
    kind: str = ""
    garment: str = "shirt_trousers"
    cloth_seed: int = 0
    distance_m: float = 2.4
    yaw_deg: float = 0.0
    noise: bool = True
    markers_noise_m: float = 0.02
    floor_bleed_px: int = 0
    bystander_m: float = 0.0
    bystander_side_m: float = 0.45
    gt_edge_m: float = 0.018
    betas: tuple[float, ...] = ()
    meshseq: Path | None = None
    meshseq_start: int = 0
    meshseq_step: int = 1
    bvh: Path | None = None
    bvh_start: int = 0
    bvh_step: int = 4
    bvh_skip_reference: bool = True
    width: int = 512
    height: int = 424
    fx: float = 365.0
    fy: float = 365.0
    cx: float = 256.0
    cy: float = 205.0

    def __post_init__(self) -> None:
        if self.motion not in PROCEDURAL + ("bvh",):
            raise ValueError(f"motion must be one of {PROCEDURAL + ('bvh',)}, got {self.motion!r}")
        if self.motion == "bvh" and self.bvh is None and self.meshseq is None:
            raise ValueError("motion 'bvh' needs the 'bvh' file parameter, got none")
        if self.n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {self.n_frames}")
        if self.kind not in ("", "motion", "turntable"):
            raise ValueError(f"kind must be 'motion', 'turntable' or '', got {self.kind!r}")
        if not self.distance_m > 0.5:
            raise ValueError(f"distance_m must exceed the sensor's 0.5 m minimum, got {self.distance_m}")
        if self.floor_bleed_px < 0:
            raise ValueError(f"floor_bleed_px must be >= 0, got {self.floor_bleed_px}")
        if not (self.bystander_m >= 0 and np.isfinite(self.bystander_side_m)):
            raise ValueError(f"bystander_m must be >= 0 and bystander_side_m finite, got {self.bystander_m} and "
                             f"{self.bystander_side_m}")
        if not self.gt_edge_m >= 0:
            raise ValueError(f"gt_edge_m must be >= 0 (0: the body model's own vertices), got {self.gt_edge_m}")
        if len(self.betas) not in (0, 10):
            raise ValueError(f"betas must have 10 values (or none), got {len(self.betas)}")

    @property
    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    @property
    def sequence_kind(self) -> str:
        return self.kind or ("turntable" if self.motion == "turntable" else "motion")


@dataclass(frozen=True)
class Synthesis:
    """A synthesised sequence.

    depth_mm : T frames of (H, W) uint16 millimetres (0 = none), subject only
    gt : T meshes, camera frame, metres (one topology)
    markers : markers.json content or None
    params : {"pose" (T,72), "betas" (10,), "trans" (T,3), "joints" (T,24,3)} or None
    """

    depth_mm: list
    gt: list
    markers: dict | None
    params: dict | None


def _yaw(params: SynthParams, n: int) -> np.ndarray:
    """(T, 3, 3) extra rotation about the model's vertical axis (turntable for meshseq)."""
    deg = np.full(n, params.yaw_deg)
    if params.motion == "turntable" and params.meshseq is not None:
        deg = deg + 360.0 * np.arange(n) / n
    return Rotation.from_euler("y", deg[:, None], degrees=True).as_matrix()


def render_frames(surfaces: np.ndarray, faces: np.ndarray, params: SynthParams) -> list[np.ndarray]:
    """(T, N, 3) camera-frame surfaces -> T frames of (H, W) uint16 mm (frame t noise seeded by (seed, t))."""
    cam, out = params.camera, []
    floor_y = float(np.max(np.asarray(surfaces)[..., 1]))
    other = (np.asarray(surfaces[0], np.float64) + [params.bystander_side_m, 0.0, params.bystander_m]
             if params.bystander_m > 0 else None)  # the bystander: the subject's frame 0, still
    for t, v in enumerate(surfaces):
        if params.noise:
            d = kinect_depth(v, faces, cam, np.random.default_rng([params.seed, t]), KinectNoise())
        else:
            d = render_depth(v, faces, cam).depth_m
        if params.floor_bleed_px:
            d = floor_bleed(d, cam, floor_y, params.floor_bleed_px, np.random.default_rng([params.seed, t, 7]))
        if other is not None:  # behind the subject: seen only where the subject is not
            b = (kinect_depth(other, faces, cam, np.random.default_rng([params.seed, t, 11]), KinectNoise())
                 if params.noise else render_depth(other, faces, cam).depth_m)
            d = np.where(d > 0, d, b)
        out.append(depth_to_mm(d))
    return out


def body_motion(params: SynthParams, rest_joints: np.ndarray) -> Motion:
    """The motion the parameters name, for a body with these rest joints (model frame)."""
    if params.motion == "bvh":
        return load_bvh_motion(Path(params.bvh), rest_joints, params.n_frames, params.bvh_start, params.bvh_step,
                               params.bvh_skip_reference)
    return procedural(params.motion, params.n_frames, rest_joints)


def synth_body(bm: BodyModel, params: SynthParams, clothing: ClothingParams | None = None) -> Synthesis:
    """Pose, dress, place and render the body model (see module docstring)."""
    betas = np.asarray(params.betas if params.betas else np.zeros(10), np.float64)
    J = bm.rest_joints(betas)[0]
    v_rest = bm.forward(np.zeros(72), betas).vertices[0]
    motion = body_motion(params, J)
    n = len(motion.pose)
    pose = motion.pose.copy()
    R_root = R_CAM_FROM_MODEL @ _yaw(params, n) @ Rotation.from_rotvec(pose[:, :3]).as_matrix()
    pose[:, :3] = Rotation.from_matrix(R_root).as_rotvec()
    mid = 0.5 * (v_rest[:, 1].max() + v_rest[:, 1].min())
    pelvis_cam = np.array([0.0, mid - J[0, 1], params.distance_m])
    offset = np.einsum("tij,tj->ti", R_CAM_FROM_MODEL @ _yaw(params, n), motion.root_offset)
    trans = pelvis_cam + offset - J[0]
    out = bm.forward(pose, betas, trans)
    clothing = clothing or ClothingParams(garment=params.garment, seed=params.cloth_seed)
    garment = dress_rest(v_rest, bm.faces, bm.weights, J, clothing)
    surfaces = animate(garment, out.T_world_from_rest, clothing, out.vertices)
    rng = np.random.default_rng([params.seed, 1_000_003])
    noisy = out.joints[0] + rng.normal(scale=params.markers_noise_m, size=(24, 3))
    markers = {"frame": 0, "joints": {name: [round(float(x), 4) for x in p] for name, p in zip(SMPL_JOINTS, noisy)}}
    if params.gt_edge_m > 0:
        # made on the rest pose, where no pose presses two surfaces together
        smap = isotropic_map(garment.rest, bm.faces, params.gt_edge_m)
        gt = [Mesh(vertices=smap.carry(s).astype(np.float32), faces=smap.faces) for s in surfaces]
    else:
        gt = [Mesh(vertices=s.astype(np.float32), faces=bm.faces) for s in surfaces]
    true = {"pose": pose, "betas": betas, "trans": trans, "joints": out.joints}
    return Synthesis(render_frames(surfaces, bm.faces, params), gt, markers, true)


def load_meshseq(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a meshseq npz: vertices (T, N, 3) float32 (Y up), faces (F, 3) int32 (no pickle)."""
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in ("vertices", "faces") if k not in z.files]
        if missing:
            raise ValueError(f"{path}: meshseq npz lacks {missing}; has {z.files}")
        v, f = np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int32)
    if v.ndim != 3 or v.shape[2] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{path}: expected vertices (T, N, 3) and faces (F, 3), got {v.shape}, {f.shape}")
    return v, f


def synth_meshseq(vertices: np.ndarray, faces: np.ndarray, params: SynthParams) -> Synthesis:
    """Place a Y-up mesh sequence (T, N, 3) in front of the camera, facing it, and render it.

    The first frame's vertical middle is put on the optical axis and its footprint
    centre ``distance_m`` ahead; frames ``meshseq_start::meshseq_step`` are used (a
    turntable spins the first of them).
    """
    v = vertices[params.meshseq_start :: params.meshseq_step]
    if params.motion == "turntable":
        v = np.repeat(v[:1], params.n_frames, axis=0)
    v = v[: params.n_frames]
    if len(v) == 0:
        raise ValueError(f"meshseq has no frames from {params.meshseq_start} (step {params.meshseq_step})")
    lo, hi = v[0].min(0), v[0].max(0)
    centre = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])])
    R = R_CAM_FROM_MODEL @ _yaw(params, len(v))  # (T, 3, 3)
    cam = np.einsum("tij,tnj->tni", R, v - centre) + [0.0, 0.0, params.distance_m]
    gt = [Mesh(vertices=s.astype(np.float32), faces=faces) for s in cam]
    return Synthesis(render_frames(cam, faces, params), gt, None, None)


def synthesise(params: SynthParams, model: dict | None = None) -> Synthesis:
    """Synthesise the sequence the parameters describe (body model arrays needed unless meshseq)."""
    if params.meshseq is not None:
        return synth_meshseq(*load_meshseq(Path(params.meshseq)), params)
    if model is None:
        raise ValueError("body-model synthesis needs the body model arrays, got None")
    return synth_body(BodyModel.from_arrays(model), params)


def meta_for(params: SynthParams, name: str, n_frames: int) -> dict:
    """The ``meta`` port (and sequence.json fields) of a synthesised sequence."""
    return {"name": name, "subject": params.subject, "kind": params.sequence_kind, "fps": float(params.fps),
            "depth_scale": 1000.0, "n_frames": n_frames, "camera": params.camera.to_json()}


def run(params: SynthParams, *, model, sequence: str) -> dict:
    """Runner entry point: ``model`` is the global body model's arrays (unused for meshseq)."""
    s = synthesise(params, model)
    return {
        "depth": [{"depth_mm": d} for d in s.depth_mm],
        "meta": meta_for(params, sequence, len(s.depth_mm)),
        "markers": s.markers,
        "gt": s.gt,
        "gt_params": s.params,
    }


STAGE = StageDef(
    name="synth", fn=run, scope="sequence", inputs=("model",), outputs=OUTPUTS, params=SynthParams,
    libraries=("numpy", "scipy", "open3d", "trimesh", "pymeshlab"),
    doc="Synthesise a clothed Kinect v2 depth sequence with ground truth (body model or meshseq).",
)


if __name__ == "__main__":
    from stages.seq.cli import main

    main()
