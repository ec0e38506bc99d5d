"""Reading and writing SMPL-layout model files: ``.npz`` and the official chumpy ``.pkl``.

The official SMPL ``.pkl`` files are Python 2 pickles holding a dict of numpy arrays,
chumpy ``Ch`` objects (whose pickled state is a dict with the array under ``"x"``) and a
scipy ``csc_matrix`` (``J_regressor``). They are read with a restricted unpickler that
maps exactly those classes to inert stand-ins and refuses every other global, so that a
model file from the internet cannot run code. No chumpy or scipy object is ever built
from the file: the stand-ins keep only arrays, converted to numpy afterwards.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np
import scipy.sparse

SMPL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")


class _ChStandIn:
    """Inert stand-in for ``chumpy.ch.Ch``: keeps the pickled state's ``x`` array."""

    def __setstate__(self, state):
        if not isinstance(state, dict) or "x" not in state:
            raise pickle.UnpicklingError(f"chumpy object without an 'x' array (state keys: "
                                         f"{sorted(state) if isinstance(state, dict) else type(state).__name__})")
        self.x = state["x"]


class _CscStandIn:
    """Inert stand-in for ``scipy.sparse.csc_matrix``: keeps data, indices, indptr, shape."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"csc_matrix state must be a dict, got {type(state).__name__}")
        self.state = state


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` limited to the stand-ins (protocol 0/1 pickles)."""
    if cls not in (_ChStandIn, _CscStandIn) or base is not object:
        raise pickle.UnpicklingError(f"refusing to reconstruct {cls!r} from {base!r}")
    return object.__new__(cls)


def _latin1_encode(text, encoding="latin1"):
    """``_codecs.encode`` as Python 3 writes bytes in protocol 0-2 pickles, latin-1 only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"refusing _codecs.encode of {type(text).__name__} with {encoding!r}")
    return text.encode("latin1")


def _numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct, scalar
    return _reconstruct, scalar


_RECONSTRUCT, _SCALAR = _numpy_reconstruct()

# (module, name) as written in the file -> the object it is allowed to become.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy._core.multiarray", "_reconstruct"): _RECONSTRUCT,
    ("numpy.core.multiarray", "scalar"): _SCALAR,
    ("numpy._core.multiarray", "scalar"): _SCALAR,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("chumpy.ch", "Ch"): _ChStandIn,
    ("scipy.sparse.csc", "csc_matrix"): _CscStandIn,
    ("scipy.sparse._csc", "csc_matrix"): _CscStandIn,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("_codecs", "encode"): _latin1_encode,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
}


class _SmplUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"refusing global {module}.{name} in an SMPL model file") from None


def _to_numpy(value):
    if isinstance(value, _ChStandIn):
        return np.asarray(value.x)
    if isinstance(value, _CscStandIn):
        st = value.state
        shape = st.get("_shape", st.get("shape"))
        return scipy.sparse.csc_matrix((st["data"], st["indices"], st["indptr"]), shape=shape).toarray()
    return value


def load_smpl_pkl(data: bytes) -> dict:
    """Unpickle an official SMPL ``.pkl`` (bytes) with the restricted unpickler.

    Returns
    -------
    dict : every entry of the file, chumpy and sparse values converted to numpy arrays.

    Raises
    ------
    pickle.UnpicklingError : the file names a class outside the allowed list.
    ValueError : the file does not hold a dict.
    """
    obj = _SmplUnpickler(io.BytesIO(data), encoding="latin1").load()
    if not isinstance(obj, dict):
        raise ValueError(f"an SMPL .pkl holds a dict, got {type(obj).__name__}")
    return {str(k): _to_numpy(v) for k, v in obj.items()}


def load_smpl_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """SMPL-layout arrays from an ``.npz`` (``allow_pickle=False``) or ``.pkl`` file.

    Parameters
    ----------
    path : str | Path, a file ending in ``.npz`` or ``.pkl``
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if suffix == ".pkl":
        return load_smpl_pkl(path.read_bytes())
    raise ValueError(f"body-model file must be .npz or .pkl, got {path.name!r}")


def save_smpl_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write SMPL-layout arrays (plus any metadata arrays) to an uncompressed ``.npz``."""
    missing = [k for k in SMPL_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"SMPL-layout arrays lack {missing}")
    for k, a in arrays.items():
        if np.asarray(a).dtype == object:
            raise ValueError(f"array {k!r} has object dtype; .npz files here never hold pickles")
    np.savez(Path(path), **{k: np.asarray(a) for k, a in arrays.items()})
