"""The ``render`` stage: a key-frame contact sheet (PNG) of input, body and posed consensus mesh.

Offscreen, no display: open3d's ``RaycastingScene`` casts one ray per pixel of the input
camera (pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1), the back-projection
of sequence-format.md, so ``t_hit`` is the depth z in metres). Meshes are shaded with a
headlight (Lambert on the vertex normals interpolated over the hit triangle); the input is colour coded by depth
(blue = near, red = far, as the paper's Figure 5), on one scale for the whole sheet, drawn
under it with its near and far depth in metres. An input without faces (a bare point
set) is splatted with a z-buffer instead. Rows are key frames, columns input / body /
consensus mesh; every tile is cropped to the union of what any tile shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import trimesh

from runner.types import Mesh, Output, StageDef
from stages.evaluate.conflict import FREE_SPACE_TOL_M, free_space_mask
from stages.o3d import o3d
from stages.seq.camera import Camera
from stages.track.freespace import depth_view

BACKGROUND = 245  # grey level of empty pixels
# Tile colours, BGR in [0, 1] (OpenCV's channel order).
BODY_BGR = np.array([0.95, 0.72, 0.55])
CMESH_BGR = np.array([0.45, 0.70, 0.95])
MARK_BGR = np.array([0.15, 0.15, 0.95])  # a mesh's vertices in seen free space (stages.evaluate.conflict), red
COLOUR_BAR_PX = 60  # height of the depth legend under the sheet (a ramp and two lines of text)


@dataclass(frozen=True)
class RenderParams:
    """n_key_frames: rows of the sheet (evenly spaced, first and last included); margin_px: crop margin;
    free_space_tol_m: metres, how deep in seen free space a vertex is drawn red (keep it
    equal to ``evaluate.free_space_tol_m``, whose figure the marks show)."""

    n_key_frames: int = 4
    margin_px: int = 12
    free_space_tol_m: float = FREE_SPACE_TOL_M

    def __post_init__(self) -> None:
        if not (np.isfinite(self.free_space_tol_m) and self.free_space_tol_m >= 0):
            raise ValueError(f"free_space_tol_m must be finite and >= 0, got {self.free_space_tol_m}")


def _o3d_rays(cam: Camera) -> np.ndarray:
    """(H, W, 6) float32 for open3d's ``cast_rays``: origin 0 and the pixel's direction
    (``Camera.rays``: z = 1, so a hit's ``t`` is its depth)."""
    d = cam.rays()
    return np.concatenate([np.zeros_like(d), d], axis=-1)


def key_frames(n_frames: int, n_key: int) -> np.ndarray:
    """(K,) int64, K <= n_key distinct frame indices evenly spaced over [0, n_frames - 1]."""
    if n_frames <= 0 or n_key <= 0:
        raise ValueError(f"key_frames needs positive counts, got n_frames={n_frames}, n_key={n_key}")
    return np.unique(np.round(np.linspace(0, n_frames - 1, n_key)).astype(np.int64))


def vertex_normals(mesh: Mesh) -> np.ndarray:
    """(N, 3) float64 unit vertex normals: the mesh's own, else trimesh's (area-weighted face normals)."""
    if mesh.vertex_normals is not None:
        n = np.asarray(mesh.vertex_normals, np.float64)
    else:
        n = np.asarray(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).vertex_normals, np.float64)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def raycast(mesh: Mesh, cam: Camera, smooth: bool = True, hits: bool = False) -> tuple:
    """Depth and normals of a triangle mesh seen from the input camera.

    Parameters
    ----------
    mesh : Mesh with (F, 3) faces, vertices in metres, camera frame
    cam : the input camera
    smooth : interpolate vertex normals over the hit triangle (barycentric); else its face normal
    hits : also return which triangle each pixel hit, and where

    Returns
    -------
    depth : (H, W) float32, metres, inf where no surface
    normals : (H, W, 3) float32, unit, camera frame (zero where no surface)
    (with ``hits``) (triangle (H, W) int64 face index, uv (H, W, 2) float64 barycentric
    coordinates of the hit's second and third vertex); meaningless where depth is inf
    """
    scene = o3d.t.geometry.RaycastingScene()
    if len(mesh.faces):
        scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(_o3d_rays(cam)))
    depth = hit["t_hit"].numpy()
    normals = hit["primitive_normals"].numpy()
    ok = np.isfinite(depth)
    if smooth and ok.any():
        vn = vertex_normals(mesh)
        tri = np.asarray(mesh.faces)[hit["primitive_ids"].numpy()[ok].astype(np.int64)]
        uv = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        w = np.column_stack([1.0 - uv.sum(1), uv[:, 0], uv[:, 1]])
        n = np.einsum("pk,pki->pi", w, vn[tri])
        normals = normals.copy()
        normals[ok] = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    if hits:
        tri = np.where(ok, hit["primitive_ids"].numpy().astype(np.int64), 0)
        return depth, normals, (tri, hit["primitive_uvs"].numpy().astype(np.float64))
    return depth, normals


def shade(depth: np.ndarray, normals: np.ndarray, cam: Camera, bgr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR: headlight Lambert shading, 0.25 ambient + 0.75 |n . view|.
    ``bgr``: (3,) one colour, or (H, W, 3) a colour per pixel, in [0, 1]."""
    d = cam.rays()
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    lam = np.abs((normals * d).sum(-1))
    img = np.full((*depth.shape, 3), BACKGROUND, np.float64)
    hit = np.isfinite(depth)
    colour = np.broadcast_to(np.asarray(bgr, np.float64), (*depth.shape, 3))
    img[hit] = 255.0 * (0.25 + 0.75 * lam[hit])[:, None] * colour[hit]
    return np.clip(img, 0, 255).astype(np.uint8)


def splat_depth(points: np.ndarray, cam: Camera) -> np.ndarray:
    """(H, W) float32 z-buffer of points (metres, camera frame): nearest z per pixel, inf elsewhere."""
    p = np.asarray(points, np.float64)
    p = p[p[:, 2] > 0]
    u = np.round(p[:, 0] / p[:, 2] * cam.fx + cam.cx).astype(np.int64)
    v = np.round(p[:, 1] / p[:, 2] * cam.fy + cam.cy).astype(np.int64)
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    depth = np.full(cam.height * cam.width, np.inf, np.float32)
    np.minimum.at(depth, v[ok] * cam.width + u[ok], p[ok, 2].astype(np.float32))
    return depth.reshape(cam.height, cam.width)


def depth_range(depths: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """(near, far) metres: the 2nd and 98th percentile of the depth over all the frames' hits
    (one colour scale for every input tile of a sheet), or None when nothing was hit."""
    hits = [d[np.isfinite(d)] for d in depths]
    hits = np.concatenate(hits) if hits else np.zeros(0)
    if not len(hits):
        return None
    lo, hi = np.percentile(hits, (2, 98))
    return float(lo), float(max(hi, lo + 1e-6))


def depth_colour(depth: np.ndarray, span: tuple[float, float] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR: jet colour map (blue near, red far) over ``span`` (near, far)
    metres, clipped; by default the image's own :func:`depth_range`."""
    img = np.full((*depth.shape, 3), BACKGROUND, np.uint8)
    hit = np.isfinite(depth)
    span = depth_range([depth]) if span is None else span
    if not hit.any() or span is None:
        return img
    lo, hi = span
    scaled = np.clip((depth[hit] - lo) / max(hi - lo, 1e-6), 0, 1)
    img[hit] = cv2.applyColorMap((255 * scaled).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    return img


def colour_bar(width: int, span: tuple[float, float], note: str | None = None) -> np.ndarray:
    """(COLOUR_BAR_PX, width, 3) uint8 BGR legend of the input tiles' colours: the jet ramp
    from ``span``'s near to its far depth (metres), labelled at both ends, and ``note``
    centred (in ``MARK_BGR``). Two lines of text: the far label goes under the near one when
    they do not fit side by side, the note on whichever line has room for it, and it is left
    out on a sheet too narrow for it (about 300 px)."""
    bar = np.full((COLOUR_BAR_PX, width, 3), 255, np.uint8)
    x0, x1 = 6, max(width - 6, 7)
    ramp = np.linspace(0, 255, x1 - x0).astype(np.uint8).reshape(1, -1)
    bar[4:16, x0:x1] = cv2.applyColorMap(np.repeat(ramp, 12, axis=0), cv2.COLORMAP_JET)
    lo, hi = span
    left, right = f"input depth: {lo:.2f} m (near)", f"{hi:.2f} m (far)"
    font, scale, gap = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 16
    size = {t: cv2.getTextSize(t, font, scale, 1)[0][0] for t in (left, right, note) if t}
    ys = (34, 52)  # the two lines' baselines
    right_line = 0 if size[left] + gap + size[right] <= x1 - x0 else 1
    grey = (40, 40, 40)
    cv2.putText(bar, left, (x0, ys[0]), font, scale, grey, 1, cv2.LINE_AA)
    cv2.putText(bar, right, (max(x1 - size[right], x0), ys[right_line]), font, scale, grey, 1, cv2.LINE_AA)
    if note:
        start = (x0 + x1 - size[note]) // 2
        for line in (0, 1):
            before = x0 + size[left] + gap if line == 0 else x0  # what the line holds left and right of the note
            after = x1 - size[right] - gap if right_line == line else x1
            if before <= start and start + size[note] <= after:
                mark = tuple(int(c) for c in np.round(255 * MARK_BGR))
                cv2.putText(bar, note, (start, ys[line]), font, scale, mark, 1, cv2.LINE_AA)
                break
    return bar


def input_depth(cloud: Mesh, cam: Camera) -> np.ndarray:
    """(H, W) float32 metres (inf where nothing) of the input: raycast, or a z-buffer splat
    (grown by a pixel) when it has no faces."""
    if len(cloud.faces):
        depth, _ = raycast(cloud, cam)
        return depth
    depth = splat_depth(cloud.vertices, cam)
    grown = cv2.erode(np.where(np.isfinite(depth), depth, 1e9).astype(np.float32), np.ones((3, 3), np.uint8))
    return np.where(grown < 1e9, grown, np.inf).astype(np.float32)


def render_mesh(mesh: Mesh, cam: Camera, bgr: np.ndarray, marked: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR of a shaded mesh (background where it has no faces). ``marked``:
    (N,) bool, vertices drawn in ``MARK_BGR`` instead (each pixel takes the colour of the hit
    triangle's vertex nearest to it)."""
    depth, normals, (tri, uv) = raycast(mesh, cam, hits=True)
    if marked is None or not np.any(marked):
        return shade(depth, normals, cam, bgr)
    colour = np.broadcast_to(np.asarray(bgr, np.float64), (*depth.shape, 3)).copy()
    ok = np.isfinite(depth)
    w = np.column_stack([1.0 - uv[ok].sum(1), uv[ok, 0], uv[ok, 1]])
    nearest = np.asarray(mesh.faces, np.int64)[tri[ok]][np.arange(ok.sum()), np.argmax(w, axis=1)]
    pix = np.flatnonzero(ok.ravel())[np.asarray(marked, bool)[nearest]]
    colour.reshape(-1, 3)[pix] = MARK_BGR
    return shade(depth, normals, cam, colour)


def _label(img: np.ndarray, text: str, height: int = 26) -> np.ndarray:
    bar = np.full((height, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def contact_sheet(tiles: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str],
                  col_labels: Sequence[str], margin_px: int) -> np.ndarray:
    """(H', W', 3) uint8 BGR grid of equally sized tiles, cropped to the union of non-background pixels.

    Parameters
    ----------
    tiles : rows of (H, W, 3) uint8 BGR images, all the same size
    row_labels, col_labels : text over each tile is "<row label>  <column label>"
    """
    stack = np.stack([t for row in tiles for t in row])
    content = (stack != BACKGROUND).any(axis=(0, 3))
    ys, xs = np.nonzero(content)
    h, w = content.shape
    if len(ys):
        y0, y1 = max(ys.min() - margin_px, 0), min(ys.max() + 1 + margin_px, h)
        x0, x1 = max(xs.min() - margin_px, 0), min(xs.max() + 1 + margin_px, w)
    else:
        y0, y1, x0, x1 = 0, h, 0, w
    labels = [f"{r}  {c}" for r in row_labels for c in col_labels]
    need = min(w, max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)[0][0] for t in labels) + 12)
    if x1 - x0 < need:  # widen the crop about its centre so that every label fits
        x0 = int(np.clip((x0 + x1 - need) // 2, 0, w - need))
        x1 = x0 + need
    gap = np.full((y1 - y0 + 26, 4, 3), 255, np.uint8)
    rows = []
    for r, row in enumerate(tiles):
        cells = []
        for c, t in enumerate(row):
            cells += [_label(t[y0:y1, x0:x1], f"{row_labels[r]}  {col_labels[c]}"), gap]
        rows.append(np.concatenate(cells[:-1], axis=1))
    return np.concatenate(rows, axis=0)


def render_sheet(cloud: Sequence[Mesh], body: Sequence[Mesh], cmesh: Sequence[Mesh] | None,
                 cam: Camera, params: RenderParams = RenderParams(),
                 depth: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """(H', W', 3) uint8 BGR contact sheet: key-frame rows of input / body / [consensus mesh].

    ``depth``: T (H, W) segmented depth frames (millimetres, 0 = none); with them the
    body's and the consensus mesh's vertices that lie in the space the frame saw empty
    (``stages.evaluate.conflict.free_space_mask`` at ``params.free_space_tol_m``, fit.json's
    free-space share) are drawn red, and the legend says so; None: no marks."""
    n = len(body)
    for name, seq in (("cloud", cloud), ("cmesh_posed", cmesh), ("depth", depth)):
        if seq is not None and len(seq) != n:
            raise ValueError(f"render: {name} has {len(seq)} frames, body has {n}")
    keys = key_frames(n, params.n_key_frames)
    cols = ["input", "body"] + ([] if cmesh is None else ["CMesh"])
    depths = [input_depth(cloud[k], cam) for k in keys]
    span = depth_range(depths)  # one colour scale for every input tile, shown under the sheet
    tiles = []
    for k, d in zip(keys, depths):
        view = None if depth is None else depth_view(depth[k], cam)

        def marks(mesh: Mesh) -> np.ndarray | None:
            return None if view is None else free_space_mask(view, mesh.vertices, params.free_space_tol_m)[1]

        row = [depth_colour(d, span), render_mesh(body[k], cam, BODY_BGR, marks(body[k]))]
        if cmesh is not None:
            row.append(render_mesh(cmesh[k], cam, CMESH_BGR, marks(cmesh[k])))
        tiles.append(row)
    sheet = contact_sheet(tiles, [f"frame {k}" for k in keys], cols, params.margin_px)
    if span is None:
        return sheet
    note = None if depth is None else "red: in the space the depth saw empty"
    return np.concatenate([sheet, colour_bar(sheet.shape[1], span, note)], axis=0)


def encode_png(img: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 BGR image."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"cv2.imencode failed for an image of shape {img.shape}")
    return buf.tobytes()


def run(params: RenderParams, *, cloud: list[Mesh], body: list[Mesh], cmesh_posed: list[Mesh] | None,
        meta: dict, depth: list[dict] | None = None) -> dict:
    """Runner entry point (sequence scope): ``{"sheet": PNG bytes}``. ``depth``: T
    {"depth_mm": (H, W)} segmented depth frames (triangulate's): with them the meshes'
    vertices in seen free space are drawn red (:func:`render_sheet`); None: no marks."""
    if "camera" not in meta:
        raise ValueError(f"render: meta has no 'camera'; keys are {sorted(meta)}")
    cam = Camera.from_meta(meta["camera"])
    cmesh = cmesh_posed if cmesh_posed else None  # an absent optional port: None or []
    frames = [np.asarray(d["depth_mm"]) for d in depth] if depth else None
    return {"sheet": encode_png(render_sheet(cloud, body, cmesh, cam, params, frames))}


STAGE = StageDef(name="render", fn=run, scope="sequence", inputs=("cloud", "body", "cmesh_posed", "meta", "depth"),
                 outputs={"sheet": Output("file", ext=".png")}, params=RenderParams,
                 libraries=("numpy", "open3d", "opencv-python-headless", "trimesh"),
                 doc="key-frame contact sheet: input / body / posed consensus mesh (offscreen raycasting)")
