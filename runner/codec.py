"""The one codec module: stage values <-> artifact files, deterministic and pickle-free.

| kind     | value                         | file                                                   |
|----------|-------------------------------|--------------------------------------------------------|
| mesh     | :class:`runner.types.Mesh`    | binary little-endian PLY (plyfile's bytes, by numpy)   |
| arrays   | ``dict[str, np.ndarray]``     | MCAP, one channel per key, message encoding ``x-npy``  |
| json     | JSON-able ``dict``            | MCAP, one channel ``json``, message encoding ``json``  |
| npz      | ``dict[str, np.ndarray]``     | ``.npz`` (zip of ``.npy``, fixed timestamps)           |
| file     | ``bytes``                     | the bytes as they are, extension ``Output.ext``        |

Encoding is deterministic: the same value gives the same bytes (sorted keys, fixed
timestamps, no wall-clock metadata), so content digests are stable across runs and
machines with the same library versions. Decoding never unpickles: ``.npy`` payloads are
read with ``allow_pickle=False`` and object dtypes are refused when writing.

Artifacts are written atomically: a temporary file in the destination folder, flushed
and fsynced, then ``os.replace`` onto its content-addressed name ``<digest><ext>``.
A crash never leaves a file under a final name that is not complete.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import secrets
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from runner.types import Mesh, Output

DIGEST_SIZE = 16  # bytes of blake2b: 32 hex characters
_CHUNK = 1 << 20
_NPY_ENCODING = "x-npy"
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


class ArtifactError(Exception):
    """An artifact file is missing, unreadable, corrupt, or a value cannot be encoded."""


def bytes_digest(data: bytes) -> str:
    """Content digest of bytes: blake2b-128, hex."""
    return hashlib.blake2b(data, digest_size=DIGEST_SIZE).hexdigest()


def file_digest(path: Path) -> str:
    """Content digest of a file (same function as :func:`bytes_digest`), read in chunks."""
    h = hashlib.blake2b(digest_size=DIGEST_SIZE)
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(_CHUNK), b""):
                h.update(block)
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return h.hexdigest()


def extension(output: Output) -> str:
    """File extension of an output's artifacts."""
    return {"mesh": ".ply", "arrays": ".mcap", "json": ".mcap", "npz": ".npz", "file": output.ext}[output.kind]


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a sibling temp file, fsync and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{os.getpid()}-{secrets.token_hex(4)}-{path.name}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------- value -> bytes


def _check_array(name: str, a: Any) -> np.ndarray:
    if not isinstance(a, np.ndarray):
        a = np.asarray(a)
    if a.dtype.hasobject:
        raise ArtifactError(f"array {name!r} has object dtype {a.dtype}; only plain dtypes can be stored")
    return a


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=False)
    return buf.getvalue()


def _mcap_bytes(messages: list[tuple[str, str, bytes, dict[str, str]]]) -> bytes:
    from mcap.writer import Writer

    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start(profile="", library="runner.codec")
    for seq, (topic, encoding, data, metadata) in enumerate(messages):
        channel = writer.register_channel(topic=topic, message_encoding=encoding, schema_id=0, metadata=metadata)
        writer.add_message(channel_id=channel, log_time=seq, publish_time=seq, data=data, sequence=seq)
    writer.finish()
    return buf.getvalue()


def canonical_json_bytes(value: Any, *, indent: int | None = None) -> bytes:
    """Deterministic JSON: sorted keys, no NaN/inf (they are refused), UTF-8."""
    try:
        text = json.dumps(value, sort_keys=True, allow_nan=False, indent=indent,
                          separators=(",", ":") if indent is None else (",", ": "))
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"value is not plain JSON: {exc}") from None
    return text.encode("utf-8")


_PLY_TYPES = {"<f4": "float", "<f8": "double", "u1": "uchar"}  # numpy -> PLY scalar type names
_PLY_DTYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1"}
_PLY_FACE = np.dtype([("n", "u1"), ("vertex_indices", "<i4", (3,))])  # "property list uchar int", triangles


def _ply_bytes(mesh: Mesh) -> bytes:
    """Binary little-endian PLY: the bytes plyfile writes for this layout (vertex x y z
    float or double, optional float normals and uchar colours; triangles as ``list uchar
    int vertex_indices``), built with numpy in one pass: plyfile writes list properties row
    by row (52 ms for a 12k-vertex mesh against about 1 ms)."""
    v = mesh.vertices
    vdtype = "<f4" if v.dtype == np.float32 else "<f8"
    fields = [("x", vdtype), ("y", vdtype), ("z", vdtype)]
    if mesh.vertex_normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if mesh.vertex_normals is not None:
        n = mesh.vertex_normals.astype(np.float32)
        vert["nx"], vert["ny"], vert["nz"] = n[:, 0], n[:, 1], n[:, 2]
    if mesh.vertex_colors is not None:
        c = mesh.vertex_colors.astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = c[:, 0], c[:, 1], c[:, 2]
    faces = np.empty(len(mesh.faces), dtype=_PLY_FACE)
    faces["n"] = 3
    faces["vertex_indices"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}"]
    header += [f"property {_PLY_TYPES[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header", ""]
    return "\n".join(header).encode("ascii") + vert.tobytes() + faces.tobytes()


def _npz_bytes(arrays: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.external_attr = 0o644 << 16
            zf.writestr(info, _npy_bytes(_check_array(name, arrays[name])))
    return buf.getvalue()


def to_bytes(output: Output, value: Any) -> bytes:
    """Serialise a stage value of ``output.kind`` to the artifact's bytes."""
    kind = output.kind
    if kind == "mesh":
        if not isinstance(value, Mesh):
            raise ArtifactError(f"a mesh output needs runner.types.Mesh, got {type(value).__name__}")
        return _ply_bytes(value)
    if kind in ("arrays", "npz"):
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise ArtifactError(f"an {kind} output needs dict[str, ndarray], got {type(value).__name__}")
        if kind == "npz":
            return _npz_bytes(value)
        messages = []
        for name in sorted(value):
            a = _check_array(name, value[name])
            messages.append((name, _NPY_ENCODING, _npy_bytes(a), {"dtype": a.dtype.str, "shape": json.dumps(a.shape)}))
        return _mcap_bytes(messages)
    if kind == "json":
        if not isinstance(value, dict):
            raise ArtifactError(f"a json output needs a dict, got {type(value).__name__}")
        return _mcap_bytes([("json", "json", canonical_json_bytes(value), {})])
    if kind == "file":
        if not isinstance(value, (bytes, bytearray, memoryview)):
            raise ArtifactError(f"a file output needs bytes, got {type(value).__name__}")
        return bytes(value)
    raise ArtifactError(f"unknown artifact kind {kind!r}")


# ---------------------------------------------------------------- bytes -> value


def _read_mcap(data: bytes, where: str) -> list[tuple[str, str, bytes]]:
    from mcap.reader import make_reader

    try:
        reader = make_reader(io.BytesIO(data))
        return [(ch.topic, ch.message_encoding, msg.data) for _, ch, msg in reader.iter_messages(log_time_order=True)]
    except Exception as exc:  # the mcap reader raises several types on corrupt input
        raise ArtifactError(f"{where}: not a readable MCAP file ({exc})") from None


def _read_npy(data: bytes, where: str) -> np.ndarray:
    try:
        return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:
        raise ArtifactError(f"{where}: not a readable .npy array ({exc})") from None


def _read_ply_fast(data: bytes) -> Mesh | None:
    """The layout :func:`_ply_bytes` writes, read by ``np.frombuffer``; None for any other
    layout (then plyfile reads it): a binary little-endian PLY with a vertex element of
    scalar float, double or uchar properties x y z [nx ny nz] [red green blue], then a face
    element of triangles (``list uchar int vertex_indices``), and nothing else."""
    end = data.find(b"end_header\n")
    if end < 0 or not data.startswith(b"ply\n"):
        return None
    lines = data[:end].decode("ascii", errors="replace").split("\n")
    if lines[1:2] != ["format binary_little_endian 1.0"]:
        return None
    elements: list[list] = []
    for line in lines[2:]:
        w = line.split()
        if len(w) == 3 and w[0] == "element":
            elements.append([w[1], int(w[2]), []])
        elif len(w) == 3 and w[0] == "property" and elements and w[1] in _PLY_DTYPES:
            elements[-1][2].append((w[2], _PLY_DTYPES[w[1]]))
        elif w == ["property", "list", "uchar", "int", "vertex_indices"] and elements and elements[-1][0] == "face":
            elements[-1][2].append(("vertex_indices", None))
        elif w:
            return None  # comments, other elements or types: plyfile's
    if [e[0] for e in elements] != ["vertex", "face"] or elements[1][2] != [("vertex_indices", None)]:
        return None
    (_, n_v, vprops), (_, n_f, _) = elements
    names = [name for name, _ in vprops]
    if names[:3] != ["x", "y", "z"] or len(set(names)) != len(names) or n_v < 0 or n_f < 0:
        return None
    vdtype = np.dtype(vprops)
    offset = end + len(b"end_header\n")
    if len(data) != offset + n_v * vdtype.itemsize + n_f * _PLY_FACE.itemsize:
        return None
    vert = np.frombuffer(data, vdtype, count=n_v, offset=offset)
    faces = np.frombuffer(data, _PLY_FACE, count=n_f, offset=offset + n_v * vdtype.itemsize)
    if not (faces["n"] == 3).all():
        return None

    def columns(keys: tuple[str, str, str]) -> np.ndarray | None:
        return np.stack([vert[k] for k in keys], axis=1) if set(keys) <= set(names) else None

    v = columns(("x", "y", "z"))
    normals, colors = columns(("nx", "ny", "nz")), columns(("red", "green", "blue"))
    return Mesh(v, faces["vertex_indices"].astype(np.int32), vertex_normals=normals, vertex_colors=colors)


def _read_ply(data: bytes, where: str) -> Mesh:
    try:
        fast = _read_ply_fast(data)
    except (ValueError, UnicodeError):
        fast = None
    if fast is not None:
        return fast
    from plyfile import PlyData

    try:
        ply = PlyData.read(io.BytesIO(data))
        vert = ply["vertex"].data
        names = vert.dtype.names
        v = np.stack([vert["x"], vert["y"], vert["z"]], axis=1)
        normals = np.stack([vert["nx"], vert["ny"], vert["nz"]], axis=1) if "nx" in names else None
        colors = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1) if "red" in names else None
        if "face" in ply and len(ply["face"].data):
            f = np.stack(ply["face"].data["vertex_indices"]).astype(np.int32)
        else:
            f = np.zeros((0, 3), np.int32)
        return Mesh(v, f, vertex_normals=normals, vertex_colors=colors)
    except Exception as exc:
        raise ArtifactError(f"{where}: not a readable PLY mesh ({exc})") from None


def from_bytes(output: Output, data: bytes, where: str = "<bytes>") -> Any:
    """Parse an artifact's bytes back into the stage value of ``output.kind``."""
    kind = output.kind
    if kind == "mesh":
        return _read_ply(data, where)
    if kind == "arrays":
        return {topic: _read_npy(payload, f"{where}[{topic}]")
                for topic, enc, payload in _read_mcap(data, where) if enc == _NPY_ENCODING}
    if kind == "json":
        msgs = [payload for topic, enc, payload in _read_mcap(data, where) if enc == "json"]
        if len(msgs) != 1:
            raise ArtifactError(f"{where}: expected one JSON message, found {len(msgs)}")
        try:
            return json.loads(msgs[0])
        except ValueError as exc:
            raise ArtifactError(f"{where}: bad JSON message ({exc})") from None
    if kind == "npz":
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                return {n[:-4]: _read_npy(zf.read(n), f"{where}[{n}]") for n in sorted(zf.namelist()) if n.endswith(".npy")}
        except zipfile.BadZipFile as exc:
            raise ArtifactError(f"{where}: not a readable .npz file ({exc})") from None
    if kind == "file":
        return data
    raise ArtifactError(f"unknown artifact kind {kind!r}")


# ---------------------------------------------------------------- files


def encode(output: Output, value: Any, dest_dir: Path) -> tuple[Path, str]:
    """Write ``value`` as a content-addressed artifact in ``dest_dir``.

    Returns
    -------
    path : Path, ``dest_dir / f"{digest}{ext}"``
    digest : str, blake2b-128 hex of the file's bytes
    """
    data = to_bytes(output, value)
    digest = bytes_digest(data)
    path = Path(dest_dir) / f"{digest}{extension(output)}"
    if not (path.exists() and path.stat().st_size == len(data)):
        atomic_write_bytes(path, data)
    return path, digest


def read_verified(path: Path, digest: str | None = None) -> bytes:
    """Read a file's bytes, checking its digest when given (``ArtifactError`` if it differs)."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if digest is not None:
        got = bytes_digest(data)
        if got != digest:
            raise ArtifactError(f"{path}: content digest {got} does not match the recorded {digest} (corrupt artifact)")
    return data


def decode(output: Output, path: Path, digest: str | None = None) -> Any:
    """Read an artifact back into its stage value, verifying its digest when given."""
    return from_bytes(output, read_verified(path, digest), str(path))
