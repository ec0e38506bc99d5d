"""Scale-invariant heat kernel signatures (Bronstein and Kokkinos 2010; paper, section 3.3).

For a vertex x with Laplace-Beltrami eigenpairs (lambda_k, phi_k) (cotangent Laplacian
L, lumped mass M, L phi = lambda M phi, phi^T M phi = 1), the heat kernel signature at
time t is h(x, t) = sum_k exp(-lambda_k t) phi_k(x)^2. Sampling t = t_min 2^(tau - 1) on
a regular grid of tau, uniform scaling of the surface by a turns into a shift of tau
by 2 log2 a plus a constant factor on h. The derivative over tau of log h removes the
factor; the magnitude of its Fourier transform over tau removes the shift (up to the
ends of the window, where the derivative decays to 0 when the window is wide enough).
Bronstein's demo: 100 eigenpairs, tau from 1 to 20 in steps of 0.2, frequencies 2..20
(1-based) kept: D = 19 values per vertex.

A depth mesh has holes, several components, stray vertices and slivers: faces of zero
area are dropped, then vertices outside components of at least
``min_component_vertices`` vertices get no descriptor (``valid`` False, zeros).

Note: ARPACK under a multi-threaded BLAS on a loaded 2-core machine was measured 10x
slower than single-threaded (6 s against 0.5 s for k = 100 on 3k vertices); run the
workers with OMP_NUM_THREADS=1 (the executor's business, not this stage's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import qdldl
import scipy.sparse as sp
from scipy.sparse.linalg import LinearOperator, eigsh

from runner.types import Mesh, Output, StageDef
from stages.track.meshops import check_mesh_arrays, component_labels, cotangent_laplacian, face_normals


@dataclass(frozen=True)
class SihksParams:
    """n_eigen eigenpairs; tau grid; t = t_min_m2 2^(tau - tau_min) (square metres);
    kept FFT bins [freq_lo, freq_hi) (0-based); components smaller than
    min_component_vertices get no descriptor; seed for ARPACK's start vector;
    arpack_ncv Lanczos vectors (at least n_eigen + 2; 0: scipy's default, 2 n_eigen + 1):
    160 for 100 eigenpairs of a ~2k-vertex mesh is about 17 % faster than the default, at
    the same eigenvalues to 1e-6 (relative; 120 is slower again)."""

    n_eigen: int = 100
    tau_min: float = 1.0
    tau_max: float = 20.0
    tau_step: float = 0.2
    t_min_m2: float = 1e-5
    freq_lo: int = 1
    freq_hi: int = 20
    min_component_vertices: int = 20
    seed: int = 0
    arpack_ncv: int = 160

    def __post_init__(self) -> None:
        if self.n_eigen < 2:
            raise ValueError(f"n_eigen must be >= 2, got {self.n_eigen}")
        if self.arpack_ncv and self.arpack_ncv < self.n_eigen + 2:
            raise ValueError(f"arpack_ncv must be 0 or >= n_eigen + 2 = {self.n_eigen + 2}, got {self.arpack_ncv}")
        if not (self.tau_step > 0 and self.tau_max > self.tau_min):
            raise ValueError(f"need tau_max > tau_min and tau_step > 0, got {self.tau_min}, {self.tau_max}, {self.tau_step}")
        if not self.t_min_m2 > 0:
            raise ValueError(f"t_min_m2 must be > 0, got {self.t_min_m2}")
        n_diff = len(self.taus()) - 1
        if not 0 <= self.freq_lo < self.freq_hi <= n_diff:
            raise ValueError(f"need 0 <= freq_lo < freq_hi <= {n_diff}, got {self.freq_lo}, {self.freq_hi}")

    def taus(self) -> np.ndarray:
        """(T,) float64 tau grid, tau_min..tau_max inclusive."""
        n = int(round((self.tau_max - self.tau_min) / self.tau_step)) + 1
        return self.tau_min + self.tau_step * np.arange(n)

    def times_m2(self) -> np.ndarray:
        """(T,) float64 diffusion times, square metres."""
        return self.t_min_m2 * 2.0 ** (self.taus() - self.tau_min)

    @property
    def dim(self) -> int:
        return self.freq_hi - self.freq_lo


def laplacian_eigenpairs(
    vertices: np.ndarray, faces: np.ndarray, k: int, *, seed: int = 0, ncv: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Lowest k eigenpairs of L phi = lambda M phi (cotangent Laplacian, lumped mass).

    Parameters
    ----------
    vertices : (N, 3) float, metres; every vertex must be in a non-degenerate face
    faces : (F, 3) int
    k : int, clipped to N - 1
    ncv : ARPACK's Lanczos vectors (0: scipy's default; clipped to N)

    Returns
    -------
    evals : (k,) float64, 1/m^2, ascending, >= 0
    evecs : (N, k) float64, M-orthonormal (units 1/m)
    """
    L, mass = cotangent_laplacian(vertices, faces)
    if (mass <= 0).any():
        raise ValueError(f"{int((mass <= 0).sum())} vertices have zero mass (in no non-degenerate face)")
    n = L.shape[0]
    k = min(k, n - 1)
    v0 = np.random.default_rng(seed).standard_normal(n)
    # the lumped mass is diagonal: with D = M^-1/2 the problem is the standard one
    # (D L D) y = lambda y, phi = D y, which ARPACK's shift-invert mode solves with a quarter
    # of the generalised mode's reverse-communication calls (no products with M)
    d = 1.0 / np.sqrt(mass)
    a = (sp.diags(d) @ L @ sp.diags(d)).tocsc()
    # shift-invert's solves with (a - sigma I), positive definite: by qdldl's sparse LDL^T,
    # not eigsh's own SuperLU, whose solve costs 5x more here (0.30 against 0.05 ms on a
    # 2k-vertex depth mesh, about 250 solves per call); the same descriptors to 1e-13
    sigma = -1e-8
    factor = qdldl.Solver(sp.triu(a - sigma * sp.identity(n, format="csc"), format="csc"), upper=True)
    op_inv = LinearOperator((n, n), matvec=lambda x: factor.solve(np.ascontiguousarray(x, np.float64)),
                            dtype=np.float64)
    evals, y = eigsh(a, k=k, sigma=sigma, which="LM", v0=v0, ncv=min(ncv, n) if ncv else None, OPinv=op_inv)
    order = np.argsort(evals)
    return np.maximum(evals[order], 0.0), d[:, None] * y[:, order]


def sihks_from_eigenpairs(evals: np.ndarray, evecs: np.ndarray, params: SihksParams) -> np.ndarray:
    """SI-HKS from eigenpairs.

    Parameters
    ----------
    evals : (K,) float64, 1/m^2
    evecs : (N, K) float64, M-orthonormal

    Returns
    -------
    (N, params.dim) float64, dimensionless
    """
    t = params.times_m2()
    hks = (evecs**2) @ np.exp(-np.outer(evals, t))  # (N, T)
    log_h = np.log(np.maximum(hks, np.finfo(np.float64).tiny))
    d_log_h = np.diff(log_h, axis=1)
    return np.abs(np.fft.fft(d_log_h, axis=1))[:, params.freq_lo : params.freq_hi]


def sihks_descriptors(
    vertices: np.ndarray, faces: np.ndarray, params: SihksParams = SihksParams()
) -> tuple[np.ndarray, np.ndarray]:
    """SI-HKS per vertex of a (possibly broken) triangle mesh.

    Parameters
    ----------
    vertices : (N, 3) float, metres (any frame: the descriptor is invariant to rigid
        motion and, up to the ends of the time window, to uniform scaling)
    faces : (F, 3) int

    Returns
    -------
    desc : (N, D) float32, D = params.dim; zeros where not valid
    valid : (N,) bool, vertex in a component of >= params.min_component_vertices vertices
    """
    v, f = check_mesh_arrays(vertices, faces)
    n = len(v)
    desc = np.zeros((n, params.dim), np.float32)
    valid = np.zeros(n, bool)
    _, area = face_normals(v, f)
    scale = np.median(area) if len(area) else 0.0
    f = f[area > 1e-12 * scale] if scale > 0 else f[:0]
    labels = component_labels(f, n)
    in_face = np.zeros(n, bool)
    in_face[f.ravel()] = True
    sizes = np.bincount(labels[in_face], minlength=labels.max() + 1 if n else 0)
    keep = in_face & (sizes[labels] >= params.min_component_vertices) if n else in_face
    if keep.sum() < 3:
        return desc, valid
    remap = np.cumsum(keep) - 1
    f = f[keep[f].all(axis=1)]
    evals, evecs = laplacian_eigenpairs(v[keep], remap[f], params.n_eigen, seed=params.seed, ncv=params.arpack_ncv)
    desc[keep] = sihks_from_eigenpairs(evals, evecs, params)
    valid[keep] = True
    return desc, valid


def run(params: SihksParams, *, mesh: Mesh) -> dict:
    """Runner entry point: ``mesh`` (triangulate's ``mesh_sub``) -> arrays {sihks, valid}."""
    desc, valid = sihks_descriptors(mesh.vertices, mesh.faces, params)
    return {"sihks": {"sihks": desc, "valid": valid}}


STAGE = StageDef(
    name="sihks",
    fn=run,
    scope="frame",
    inputs=("mesh",),
    outputs={"sihks": Output("arrays")},
    params=SihksParams,
    libraries=("numpy", "scipy", "qdldl"),
    doc="scale-invariant heat kernel signature per vertex of the subsampled point-cloud mesh",
)
