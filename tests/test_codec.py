"""runner.codec: round trips, determinism, corruption detection, no pickle."""

import io
import pickle

import numpy as np
import pytest

from runner.codec import ArtifactError, decode, encode, file_digest, from_bytes, to_bytes
from runner.types import Mesh, Output


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _mesh(rng, dtype=np.float64, normals=True, colors=True):
    v = rng.random((7, 3)).astype(dtype)
    f = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6]], np.int32)
    n = rng.random((7, 3)).astype(np.float32) if normals else None
    c = rng.integers(0, 255, (7, 3), dtype=np.uint8) if colors else None
    return Mesh(v, f, vertex_normals=n, vertex_colors=c)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_mesh_round_trip_exact(tmp_path, rng, dtype):
    m = _mesh(rng, dtype)
    path, digest = encode(Output("mesh"), m, tmp_path)
    assert path.name == f"{digest}.ply" and file_digest(path) == digest
    r = decode(Output("mesh"), path, digest)
    assert r.vertices.dtype == dtype
    np.testing.assert_array_equal(r.vertices, m.vertices)
    np.testing.assert_array_equal(r.faces, m.faces)
    np.testing.assert_array_equal(r.vertex_normals, m.vertex_normals)
    np.testing.assert_array_equal(r.vertex_colors, m.vertex_colors)


def test_mesh_without_optional_attributes_and_without_faces(tmp_path, rng):
    m = Mesh(rng.random((4, 3)), np.zeros((0, 3), np.int32))
    r = decode(Output("mesh"), encode(Output("mesh"), m, tmp_path)[0])
    assert r.vertex_normals is None and r.vertex_colors is None and r.faces.shape == (0, 3)
    np.testing.assert_array_equal(r.vertices, m.vertices)


def _plyfile_bytes(mesh: Mesh) -> bytes:
    """The reference: the same layout written by plyfile (what the codec wrote before)."""
    from plyfile import PlyData, PlyElement

    v = mesh.vertices
    t = "f4" if v.dtype == np.float32 else "f8"
    fields = [("x", t), ("y", t), ("z", t)]
    fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")] if mesh.vertex_normals is not None else []
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if mesh.vertex_colors is not None else []
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v.T
    if mesh.vertex_normals is not None:
        vert["nx"], vert["ny"], vert["nz"] = mesh.vertex_normals.T
    if mesh.vertex_colors is not None:
        vert["red"], vert["green"], vert["blue"] = mesh.vertex_colors.T
    faces = np.empty(len(mesh.faces), dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = mesh.faces
    ply = PlyData([PlyElement.describe(vert, "vertex"),
                   PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"})], text=False, byte_order="<")
    buf = io.BytesIO()
    ply.write(buf)
    return buf.getvalue()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("normals,colors", [(True, True), (True, False), (False, True), (False, False)])
def test_mesh_bytes_are_plyfiles_and_read_back_either_way(rng, dtype, normals, colors):
    """numpy writes the bytes plyfile writes (the same digests as before), and the fast
    reader gives what plyfile reads; a layout it does not know goes to plyfile."""
    from runner.codec import _read_ply_fast

    for m in (_mesh(rng, dtype, normals, colors), Mesh(rng.random((5, 3)).astype(dtype), np.zeros((0, 3), np.int32))):
        data = to_bytes(Output("mesh"), m)
        assert data == _plyfile_bytes(m)
        fast = _read_ply_fast(data)
        assert fast is not None
        for got in (fast, from_bytes(Output("mesh"), data)):
            assert got.vertices.dtype == dtype and got.faces.dtype == np.int32
            np.testing.assert_array_equal(got.vertices, m.vertices)
            np.testing.assert_array_equal(got.faces, m.faces)
            for a, b in ((got.vertex_normals, m.vertex_normals), (got.vertex_colors, m.vertex_colors)):
                assert (a is None) == (b is None) and (a is None or np.array_equal(a, b))
    # a comment line, a quad, or a truncated body: not the codec's layout, left to plyfile
    data = to_bytes(Output("mesh"), _mesh(rng, dtype, normals, colors))
    commented = data.replace(b"format binary_little_endian 1.0\n", b"format binary_little_endian 1.0\ncomment x\n")
    assert _read_ply_fast(commented) is None
    np.testing.assert_array_equal(from_bytes(Output("mesh"), commented).faces, _mesh(np.random.default_rng(0)).faces)
    quad = bytearray(data)
    quad[len(data) - 13] = 4  # the last face's count
    assert _read_ply_fast(bytes(quad)) is None
    assert _read_ply_fast(data[:-1]) is None
    assert _read_ply_fast(data.replace(b"element face 3", b"element face -3")) is None
    with pytest.raises(ArtifactError, match="not a readable PLY"):
        from_bytes(Output("mesh"), data[:-1], "cut.ply")


def test_arrays_json_npz_round_trip(tmp_path, rng):
    arrays = {"pose": rng.random(72), "flag": np.array(True), "name": np.array("demo"),
              "depth_mm": rng.integers(0, 4000, (4, 5), dtype=np.uint16), "empty": np.zeros((0, 3))}
    for kind in ("arrays", "npz"):
        r = decode(Output(kind), encode(Output(kind), arrays, tmp_path)[0])
        assert sorted(r) == sorted(arrays)
        for k in arrays:
            assert r[k].dtype == arrays[k].dtype and r[k].shape == arrays[k].shape
            np.testing.assert_array_equal(r[k], arrays[k])
    meta = {"fps": 30.0, "camera": {"fx": 365.0}, "kind": "motion", "list": [1, 2]}
    assert decode(Output("json"), encode(Output("json"), meta, tmp_path)[0]) == meta
    data = b"\x89PNG..."
    assert decode(Output("file", ext=".png"), encode(Output("file", ext=".png"), data, tmp_path)[0]) == data


def test_encoding_is_deterministic(rng):
    m = _mesh(rng)
    arrays = {"b": rng.random(3), "a": np.arange(4)}
    for out, value in [(Output("mesh"), m), (Output("arrays"), arrays), (Output("npz"), arrays),
                       (Output("json"), {"b": 1, "a": [1.5]})]:
        assert to_bytes(out, value) == to_bytes(out, value)
    # key order does not matter
    assert to_bytes(Output("arrays"), {"a": np.arange(4), "b": arrays["b"]}) == to_bytes(Output("arrays"), arrays)


def test_corruption_is_detected(tmp_path, rng):
    path, digest = encode(Output("arrays"), {"x": rng.random(100)}, tmp_path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="digest"):
        decode(Output("arrays"), path, digest)
    path.write_bytes(bytes(data[:20]))
    with pytest.raises(ArtifactError):
        decode(Output("arrays"), path)
    with pytest.raises(ArtifactError, match="cannot read"):
        decode(Output("mesh"), tmp_path / "missing.ply")


def test_refuses_object_arrays_and_pickled_npy():
    with pytest.raises(ArtifactError, match="object dtype"):
        to_bytes(Output("arrays"), {"x": np.array([{"a": 1}], dtype=object)})
    # a .npz whose member is a pickled object array must not be unpickled
    buf = io.BytesIO()
    np.savez(buf, x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ArtifactError, match="npy"):
        from_bytes(Output("npz"), buf.getvalue())
    with pytest.raises(ArtifactError, match="JSON"):
        to_bytes(Output("json"), {"x": float("nan")})
    with pytest.raises(ArtifactError, match="Mesh"):
        to_bytes(Output("mesh"), pickle.dumps(1))
