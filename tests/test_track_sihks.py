"""sihks: rigid and scale invariance, noise stability, symmetry, broken depth meshes."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pykdtree.kdtree import KDTree

from runner.types import Mesh
from stages.track.sihks import STAGE, SihksParams, run, sihks_descriptors
from stages.track.triangulate import subsample_mesh, triangulate_depth

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kinect_v1" / "skeltrack_depth.npz"
RADII = np.array([0.3, 0.2, 0.12])  # metres: a limb- or torso-sized ellipsoid, three distinct axes


@pytest.fixture(scope="module")
def ellipsoid():
    m = trimesh.creation.uv_sphere(radius=1.0, count=[32, 32])
    v = np.asarray(m.vertices) * RADII
    f = np.asarray(m.faces)
    desc, valid = sihks_descriptors(v, f)
    return v, f, desc, valid


def rel(a, b):
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(a, axis=1)


def random_pair_distance(desc, rng):
    return np.median(rel(desc, desc[rng.permutation(len(desc))]))


def test_shape_and_validity(ellipsoid):
    v, _, desc, valid = ellipsoid
    assert desc.shape == (len(v), SihksParams().dim) == (len(v), 19)
    assert desc.dtype == np.float32 and valid.all() and np.isfinite(desc).all()


def test_invariant_to_rigid_motion(ellipsoid):
    v, f, desc, _ = ellipsoid
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [0, c, s], [0, -s, c]])
    moved, _ = sihks_descriptors(v @ R.T + [0.3, -1.0, 2.5], f)
    assert rel(desc, moved).max() < 1e-5


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_invariant_to_uniform_scaling(ellipsoid, scale):
    v, f, desc, _ = ellipsoid
    scaled, _ = sihks_descriptors(v * scale, f)
    err = rel(desc, scaled)
    assert np.median(err) < 0.02 and np.percentile(err, 95) < 0.03
    # without the derivative and FFT, the plain HKS would change by a factor scale^2
    assert np.median(err) < 0.5 * random_pair_distance(desc, np.random.default_rng(0))


def test_stable_under_small_noise(ellipsoid):
    v, f, desc, _ = ellipsoid
    rng = np.random.default_rng(1)
    noisy, _ = sihks_descriptors(v + rng.normal(0.0, 0.001, v.shape), f)
    assert np.median(rel(desc, noisy)) < 0.25 * random_pair_distance(desc, rng)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_mirror_symmetric_points_match(ellipsoid, axis):
    v, _, desc, _ = ellipsoid
    mirror = v.copy()
    mirror[:, axis] *= -1
    dist, j = KDTree(v).query(mirror)
    assert dist.max() < 1e-9  # the uv sphere's vertex set is mirror-symmetric
    sym = np.median(rel(desc, desc[j]))
    assert sym < 0.1 * random_pair_distance(desc, np.random.default_rng(2))


def test_broken_depth_like_mesh(ellipsoid):
    v, f, desc, _ = ellipsoid
    n = len(v)
    front = f[(v[f].mean(axis=1)[:, 2] < 0.02)]  # the camera-facing half: a surface with a border
    used = np.unique(front)
    extra = np.array([[5.0, 5, 5], [6.0, 6, 6], [6.1, 6, 6], [6.0, 6.1, 6]])  # stray vertex, tiny triangle
    vv = np.concatenate([v, extra, v + [1.0, 0, 0]])
    ff = np.concatenate([
        front,
        [[n + 1, n + 2, n + 3]],
        [[0, 0, 1], [used[0], used[1], used[1]]],  # degenerate faces
        f + n + 4,  # a second, closed component
    ])
    before = (vv.copy(), ff.copy())
    d, ok = sihks_descriptors(vv, ff)
    assert np.array_equal(vv, before[0]) and np.array_equal(ff, before[1])
    assert np.isfinite(d).all()
    expect = np.zeros(len(vv), bool)
    expect[used] = True
    expect[n + 4 :] = True
    assert np.array_equal(ok, expect)
    assert not d[~ok].any() and (np.linalg.norm(d[ok], axis=1) > 0).all()
    # degenerate faces are ignored: the same mesh without them gives the same result
    d2, _ = sihks_descriptors(vv, np.delete(ff, [len(front) + 1, len(front) + 2], axis=0))
    np.testing.assert_allclose(d, d2, rtol=1e-5, atol=1e-6)


def test_stage_and_params():
    m = trimesh.creation.icosphere(subdivisions=2)
    out = run(SihksParams(n_eigen=30), mesh=Mesh(np.asarray(m.vertices) * 0.2, np.asarray(m.faces)))
    assert set(out) == set(STAGE.outputs) and out["sihks"]["sihks"].shape == (162, 19)
    assert out["sihks"]["valid"].all()
    with pytest.raises(ValueError, match="freq_hi"):
        SihksParams(freq_hi=500)
    with pytest.raises(ValueError, match="-1"):
        SihksParams(t_min_m2=-1)
    empty, ok = sihks_descriptors(np.zeros((0, 3)), np.zeros((0, 3), int))
    assert empty.shape == (0, 19) and ok.shape == (0,)


@pytest.mark.shared
@pytest.mark.skipif(not SHARED.exists(), reason="../shared/data absent")
def test_real_kinect_v1_frames():
    frames = np.load(SHARED, allow_pickle=False)["depth_mm"][::6]
    cam = {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}
    for d in frames:
        v, f, _, _ = triangulate_depth(d, cam)
        vs, fs, _ = subsample_mesh(v, f, 2000)
        desc, ok = sihks_descriptors(vs, fs)
        assert desc.shape == (len(vs), 19) and np.isfinite(desc).all()
        assert ok.mean() > 0.9


def test_eigenpairs_solve_the_generalised_problem(ellipsoid):
    """laplacian_eigenpairs (solved in the standard form D L D, D = M^-1/2) gives the lowest
    eigenpairs of L phi = lambda M phi, as a dense generalised solver does, M-orthonormal."""
    import scipy.linalg

    from stages.track.meshops import cotangent_laplacian
    from stages.track.sihks import laplacian_eigenpairs

    v, f = ellipsoid[:2]
    evals, evecs = laplacian_eigenpairs(v, f, 30)
    L, mass = cotangent_laplacian(v, f)
    dense = scipy.linalg.eigh(L.toarray(), np.diag(mass), eigvals_only=True, subset_by_index=[0, 29])
    np.testing.assert_allclose(evals, np.maximum(dense, 0.0), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(evecs.T @ (mass[:, None] * evecs), np.eye(30), atol=1e-8)
    residual = L @ evecs - mass[:, None] * evecs * evals
    assert np.abs(residual).max() < 1e-6 * max(1.0, evals.max())
    fewer, _ = laplacian_eigenpairs(v, f, 30, ncv=45)  # fewer Lanczos vectors: the same eigenvalues
    np.testing.assert_allclose(fewer, evals, rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="arpack_ncv"):
        SihksParams(n_eigen=100, arpack_ncv=101)
