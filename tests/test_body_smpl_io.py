"""Official SMPL .pkl files through the restricted unpickler; malicious pickles refused (issue 3)."""

import pickle
import sys
import types

import numpy as np
import pytest

from stages.body.model import BodyModel
from stages.body.smpl_io import load_smpl_arrays, load_smpl_pkl, save_smpl_npz
from stages.body.toy import make_toy_model


def _fake_module(monkeypatch, modname, clsname):
    """A class whose pickled global name is ``modname.clsname`` (as in the official files)."""
    mod = types.ModuleType(modname)
    cls = type(clsname, (object,), {"__module__": modname})
    setattr(mod, clsname, cls)
    monkeypatch.setitem(sys.modules, modname, mod)
    parent = modname.rsplit(".", 1)[0]
    if parent not in sys.modules:
        monkeypatch.setitem(sys.modules, parent, types.ModuleType(parent))
    return cls


def _smpl_like_pickle(monkeypatch, arrays, protocol):
    Ch = _fake_module(monkeypatch, "chumpy.ch", "Ch")
    Csc = _fake_module(monkeypatch, "scipy.sparse.csc", "csc_matrix")

    def ch(a):
        o = Ch.__new__(Ch)
        o.__dict__.update({"x": a, "_dirty_vars": set()})
        return o

    jr = arrays["J_regressor"]
    rows, cols = np.nonzero(jr.T)  # column-major order of the (24, N) matrix
    indptr = np.searchsorted(rows, np.arange(jr.shape[1] + 1))
    csc = Csc.__new__(Csc)
    csc.__dict__.update({"data": jr[cols, rows], "indices": cols.astype(np.int32),
                         "indptr": indptr.astype(np.int32), "_shape": jr.shape, "maxprint": 50})
    obj = {
        "v_template": ch(arrays["v_template"]), "shapedirs": ch(arrays["shapedirs"]),
        "posedirs": ch(arrays["posedirs"]), "J_regressor": csc, "weights": ch(arrays["weights"]),
        "kintree_table": arrays["kintree_table"], "f": arrays["f"].astype(np.uint32),
        "bs_type": "lrotmin", "bs_style": "lbs",
    }
    return pickle.dumps(obj, protocol=protocol)


@pytest.mark.parametrize("protocol", [0, 2])
def test_chumpy_pickle_loads_and_matches(monkeypatch, tmp_path, protocol):
    arrays = make_toy_model(with_posedirs=True)
    data = _smpl_like_pickle(monkeypatch, arrays, protocol)
    (tmp_path / "basicModel.pkl").write_bytes(data)
    loaded = load_smpl_arrays(tmp_path / "basicModel.pkl")
    np.testing.assert_array_equal(loaded["J_regressor"], arrays["J_regressor"])
    np.testing.assert_array_equal(loaded["shapedirs"], arrays["shapedirs"])
    assert loaded["bs_type"] == "lrotmin"
    rng = np.random.default_rng(0)
    pose, betas = rng.normal(size=72) * 0.4, rng.normal(size=10)
    a = BodyModel.from_arrays(arrays).forward(pose, betas).vertices
    b = BodyModel.load(tmp_path / "basicModel.pkl").forward(pose, betas).vertices
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)  # same values; memory layout may differ


class _Evil:
    def __reduce__(self):
        return (eval, ("__import__('os').system('echo pwned')",))


class _EvilPosix:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


@pytest.mark.parametrize("payload", [_Evil(), _EvilPosix(), {"v_template": _Evil()}])
def test_malicious_pickle_is_refused(tmp_path, payload, capfd):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(payload, protocol=2))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        load_smpl_arrays(path)
    assert "pwned" not in capfd.readouterr().out


def test_other_refusals(tmp_path):
    with pytest.raises(ValueError, match="holds a dict"):
        load_smpl_pkl(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match=".npz or .pkl"):
        load_smpl_arrays(tmp_path / "model.obj")
    with pytest.raises(ValueError, match="object dtype"):
        save_smpl_npz(tmp_path / "m.npz", dict(make_toy_model(), extra=np.array([None])))
