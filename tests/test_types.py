import numpy as np
import pytest

from runner.types import Mesh, Output, Registry, StageDef


def test_mesh_rejects_bad_shapes_and_indices():
    v = np.zeros((3, 3))
    Mesh(v, np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Mesh(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="out of range"):
        Mesh(v, np.array([[0, 1, 3]]))
    with pytest.raises(ValueError, match="vertex_normals"):
        Mesh(v, np.array([[0, 1, 2]]), vertex_normals=np.zeros((2, 3)))
    assert Mesh(v, np.zeros((0,), int)).faces.shape == (0, 3)


def test_output_and_registry_validation():
    with pytest.raises(ValueError, match="kind"):
        Output("pickle")
    with pytest.raises(ValueError, match="ext"):
        Output("file")
    s = StageDef(name="a", fn=print, scope="frame", inputs=(), outputs={})
    with pytest.raises(ValueError, match="twice"):
        Registry.of(s, s)
    with pytest.raises(ValueError, match="scope"):
        StageDef(name="b", fn=print, scope="weekly", inputs=(), outputs={})
