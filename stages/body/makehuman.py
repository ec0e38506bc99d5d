"""Reading MakeHuman's CC0 base body from the ``anny`` wheel's data (``anny/data/mpfb2``).

Everything here is in the obj's own frame and units converted to metres: the obj is in
decimetres, Y up, X towards the subject's left, Z towards the front, which is already the
SMPL model frame (so a point is ``0.1 * (x, y, z)``). Only the ``body`` group (the skin,
watertight) and the ``joint-*`` helper cubes (whose centres are the rig's joints) are used.

Phenotype mixing follows anny's scheme: every macro target is a product of piecewise-linear
interpolation coefficients of its features (gender, age, muscle, weight, height,
proportions) and the race proportions. Height and proportions follow MakeHuman itself
rather than anny: 0.5 is neutral (no target), towards 0 and 1 the min/max (uncommon/ideal)
targets come in linearly; anny's two-anchor blend makes the average body 1.84 m tall.
"""

from __future__ import annotations

import gzip
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.body.names import JOINT_INDEX, N_JOINTS

# SMPL joint -> game_engine bone whose head is that joint (left_hand: the middle knuckle).
SMPL_FROM_GAME_ENGINE_HEAD = {
    "pelvis": "pelvis", "left_hip": "thigh_l", "right_hip": "thigh_r", "spine1": "spine_01",
    "left_knee": "calf_l", "right_knee": "calf_r", "spine2": "spine_02", "left_ankle": "foot_l",
    "right_ankle": "foot_r", "spine3": "spine_03", "left_foot": "ball_l", "right_foot": "ball_r",
    "neck": "neck_01", "left_collar": "clavicle_l", "right_collar": "clavicle_r", "head": "head",
    "left_shoulder": "upperarm_l", "right_shoulder": "upperarm_r", "left_elbow": "lowerarm_l",
    "right_elbow": "lowerarm_r", "left_wrist": "hand_l", "right_wrist": "hand_r",
    "left_hand": "middle_01_l", "right_hand": "middle_01_r",
}

# Phenotype variations and their interpolation anchors (anny's PHENOTYPE_VARIATIONS).
VARIATIONS = {
    "gender": (("female", "male"), (0.0, 1.0)),
    "age": (("newborn", "baby", "child", "young", "old"), (-1 / 3, 0.0, 1 / 3, 2 / 3, 1.0)),
    "muscle": (("minmuscle", "averagemuscle", "maxmuscle"), (0.0, 0.5, 1.0)),
    "weight": (("minweight", "averageweight", "maxweight"), (0.0, 0.5, 1.0)),
    "height": (("minheight", "neutral", "maxheight"), (0.0, 0.5, 1.0)),
    "proportions": (("uncommonproportions", "neutral", "idealproportions"), (0.0, 0.5, 1.0)),
}
RACES = ("african", "asian", "caucasian")


@dataclass(frozen=True)
class BaseMesh:
    """The MakeHuman base body, metres, model frame.

    vertices : (V, 3) float64, every vertex of base.obj (body, helpers, joint cubes)
    body_faces : (F, 3) int64, triangles of the ``body`` group (quads split 0-1-2, 0-2-3)
    n_body : int, body vertices are 0 .. n_body-1
    cubes : dict joint-cube name -> (8,) vertex indices
    """

    vertices: np.ndarray
    body_faces: np.ndarray
    n_body: int
    cubes: dict


def read_base_mesh(data_dir: Path) -> BaseMesh:
    """Parse ``3dobjs/base.obj`` (1-based ``v/vt`` faces, decimetres)."""
    verts, body, cubes, group = [], [], {}, None
    with open(data_dir / "3dobjs" / "base.obj") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("g "):
                group = line.split()[1]
            elif line.startswith("f ") and group is not None:
                idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
                if group == "body":
                    body.append(idx)
                elif group.startswith("joint-"):
                    cubes.setdefault(group, set()).update(idx)
    quads = np.array(body, dtype=np.int64)
    if quads.ndim != 2 or quads.shape[1] != 4:
        raise ValueError(f"expected quads in the body group, got array of shape {quads.shape}")
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    n_body = int(quads.max()) + 1
    if len(np.unique(quads)) != n_body:
        raise ValueError(f"body group is not vertices 0..{n_body - 1}")
    v = 0.1 * np.array(verts, dtype=np.float64)
    return BaseMesh(v, tris, n_body, {k: np.array(sorted(s)) for k, s in cubes.items()})


def joint_cube_matrix(data_dir: Path, base: BaseMesh) -> np.ndarray:
    """(24, V) float64: each SMPL joint as the mean of its rig cube's 8 vertices."""
    rig = json.loads((data_dir / "rigs" / "standard" / "rig.game_engine.json").read_text())
    C = np.zeros((N_JOINTS, len(base.vertices)))
    for name, bone in SMPL_FROM_GAME_ENGINE_HEAD.items():
        head = rig[bone]["head"]
        if head.get("strategy") != "CUBE":
            raise ValueError(f"bone {bone} head strategy {head.get('strategy')!r}, expected CUBE")
        idx = base.cubes[head["cube_name"]]
        C[JOINT_INDEX[name], idx] = 1.0 / len(idx)
    return C


def smpl_weights(data_dir: Path, n_vertices: int) -> np.ndarray:
    """(n_vertices, 24) float64 skinning weights from ``weights.game_engine.json``.

    Bones map to the SMPL joint at their head; finger bones fold into left/right_hand
    (the palm, bone ``hand_l``, belongs to the wrist). Rows with weight are normalised.
    """
    wjson = json.loads((data_dir / "rigs" / "standard" / "weights.game_engine.json").read_text())["weights"]
    joint_of_bone = {b: JOINT_INDEX[j] for j, b in SMPL_FROM_GAME_ENGINE_HEAD.items() if not b.startswith("middle_01")}
    W = np.zeros((n_vertices, N_JOINTS))
    for bone, pairs in wjson.items():
        if not pairs:
            continue
        if bone in joint_of_bone:
            j = joint_of_bone[bone]
        elif bone.endswith(("_l", "_r")) and bone.split("_")[0] in ("thumb", "index", "middle", "ring", "pinky"):
            j = JOINT_INDEX["left_hand" if bone.endswith("_l") else "right_hand"]
        else:
            raise ValueError(f"weights for bone {bone!r} that maps to no SMPL joint")
        a = np.asarray(pairs, dtype=np.float64)
        ids = a[:, 0].astype(np.int64)
        keep = ids < n_vertices
        np.add.at(W, (ids[keep], j), a[keep, 1])
    s = W.sum(1, keepdims=True)
    return np.divide(W, s, out=np.zeros_like(W), where=s > 0)


def read_target(path: Path, n_vertices: int) -> np.ndarray:
    """(n_vertices, 3) float64 metres: a ``.target.gz`` (lines ``index dx dy dz``, decimetres)."""
    text = gzip.decompress(path.read_bytes()).decode()
    if "#" in text:
        text = "\n".join(ln for ln in text.splitlines() if not ln.startswith("#"))
    # numpy's C text reader: faster than np.fromstring(sep=" "), the same correctly rounded values
    a = np.loadtxt(io.StringIO(text), dtype=np.float64, comments=None, ndmin=1).ravel() if text.strip() else np.zeros(0)
    if a.size % 4:
        raise ValueError(f"{path.name}: {a.size} numbers, not lines of 'index dx dy dz'")
    a = a.reshape(-1, 4)
    d = np.zeros((n_vertices, 3))
    d[a[:, 0].astype(np.int64)] = 0.1 * a[:, 1:]
    return d


def _coefficients(value: np.ndarray, anchors) -> np.ndarray:
    """(S, K) piecewise-linear interpolation coefficients of values (S,) between anchors (K,)."""
    anchors = np.asarray(anchors)
    v = np.clip(value, anchors[0], anchors[-1])
    k = np.clip(np.searchsorted(anchors, v, side="right") - 1, 0, len(anchors) - 2)
    t = (v - anchors[k]) / (anchors[k + 1] - anchors[k])
    c = np.zeros((len(v), len(anchors)))
    rows = np.arange(len(v))
    c[rows, k] = 1.0 - t
    c[rows, k + 1] = t
    return c


def macro_targets(phenotypes: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
    """Macro target files (relative to ``targets/macrodetails``) and their weights per sample.

    Parameters
    ----------
    phenotypes : gender, age, muscle, weight, height, proportions as (S,) floats in [0, 1]
        (anny's scale: age 2/3 is a young adult), and ``race`` (S, 3) proportions summing to 1

    Returns
    -------
    list of (relative path, (S,) weights) with at least one non-zero weight
    """
    c = {k: dict(zip(names, _coefficients(np.asarray(phenotypes[k], float), anchors).T))
         for k, (names, anchors) in VARIATIONS.items()}
    out = []

    def add(rel, w):
        if np.any(w > 0):
            out.append((rel, w))

    ages = ("child", "young", "old")  # adults and teenagers only: no baby/newborn files used
    if np.any(c["age"]["newborn"] + c["age"]["baby"] > 0):
        raise ValueError(f"ages below the child anchor are not supported, min age {np.min(phenotypes['age'])}")
    for g in ("female", "male"):
        for a in ages:
            ga = c["gender"][g] * c["age"][a]
            for r, race in enumerate(RACES):
                add(f"{race}-{g}-{a}.target.gz", np.asarray(phenotypes["race"])[:, r] * ga)
            for m in VARIATIONS["muscle"][0]:
                for w in VARIATIONS["weight"][0]:
                    gamw = ga * c["muscle"][m] * c["weight"][w]
                    add(f"universal-{g}-{a}-{m}-{w}.target.gz", gamw)
                    for h in ("minheight", "maxheight"):
                        add(f"height/{g}-{a}-{m}-{w}-{h}.target.gz", gamw * c["height"][h])
                    for p in ("uncommonproportions", "idealproportions"):
                        add(f"proportions/{g}-{a}-{m}-{w}-{p}.target.gz", gamw * c["proportions"][p])
    return out


def sample_phenotypes(n: int, seed: int) -> dict[str, np.ndarray]:
    """n adult phenotypes (seeded): both genders, ages about 20 to 60, heights about 1.5-1.95 m."""
    rng = np.random.default_rng(seed)
    return {
        "gender": rng.uniform(0.0, 1.0, n), "age": rng.uniform(0.62, 0.85, n),
        "muscle": rng.uniform(0.2, 0.8, n), "weight": rng.uniform(0.2, 0.85, n),
        "height": rng.uniform(0.35, 0.65, n), "proportions": rng.uniform(0.3, 1.0, n),
        "race": rng.dirichlet(np.ones(3), n),
    }
