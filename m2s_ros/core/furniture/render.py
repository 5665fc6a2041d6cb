"""IKEA-style line drawings: black silhouettes and crease edges on white, hidden lines removed, no shading.

A small z-buffer rasteriser in numpy (all triangles at once) fills depth, part-id and normal buffers; lines are
where the part id changes (silhouettes, part boundaries; drawn on the nearer side), where the normal turns by more
than a crease angle, or where the depth jumps within one part. Cameras are orthographic by default, like manual
drawings, with the camera frame in OpenCV axes (x right, y down, z forward) and its origin at the drawn object's
centroid; pixel = (x * scale + S/2, y * scale + S/2).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import trimesh

from .item import Item

log = logging.getLogger(__name__)

DEFAULT_SIZE = 576


@dataclass(frozen=True)
class Camera:
    """A manual camera. `T_cam_world` maps item-frame points to camera frame (OpenCV axes).

    Orthographic: pixel = (x * scale + cx, y * scale + cy). Perspective: pixel = (f x / z + cx, f y / z + cy).
    """

    T_cam_world: np.ndarray
    size: int = DEFAULT_SIZE
    scale: float = 1000.0
    ortho: bool = True
    focal: float = 1000.0

    @property
    def center(self) -> float:
        return self.size / 2.0

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixel coordinates and (N,) depths of camera-frame points."""
        p = np.asarray(points_cam, float)
        if self.ortho:
            uv = p[:, :2] * self.scale + self.center
        else:
            z = np.maximum(p[:, 2], 1e-6)
            uv = p[:, :2] * (self.focal / z)[:, None] + self.center
        return uv, p[:, 2]

    def project_world(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points, float) @ self.T_cam_world[:3, :3].T + self.T_cam_world[:3, 3]
        return self.project(p)


def look_rotation(azimuth: float, elevation: float, up: np.ndarray) -> np.ndarray:
    """R_cam_world of a camera looking at the origin from azimuth `azimuth` (radians, about `up`) and polar angle
    `elevation` (radians from the zenith). Image y points down along the projected up axis."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    # a right-handed basis (e1, e2, up): for z up (x, y, z); for y up (IKEA-Manual) (z, x, y)
    k = int(np.argmax(np.abs(up)))
    e1 = np.eye(3)[(k + 1) % 3]
    e1 = e1 - up * (e1 @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    d = np.sin(elevation) * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2) + np.cos(elevation) * up  # towards camera
    z = -d
    y = -(up - z * (up @ z))
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def sample_view(rng: np.random.Generator, azimuth_jitter_deg: float = 15.0,
                elevation_deg: tuple[float, float] = (30.0, 60.0)) -> tuple[float, float]:
    """The paper's camera distribution: azimuth on one of the four diagonals +- jitter, elevation 30-60 deg
    from the zenith. Returns (azimuth, elevation) in radians."""
    diag = (45.0 + 90.0 * int(rng.integers(0, 4)))
    az = np.deg2rad(diag + rng.uniform(-azimuth_jitter_deg, azimuth_jitter_deg))
    el = np.deg2rad(rng.uniform(*elevation_deg))
    return float(az), float(el)


def surface_centroid(meshes: Sequence[trimesh.Trimesh]) -> np.ndarray:
    """Area-weighted centroid of the meshes' surfaces (the camera origin for a step's joined result)."""
    tot = 0.0
    acc = np.zeros(3)
    for m in meshes:
        if len(m.faces) == 0:
            continue
        tri = m.triangles
        a = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
        acc += (a[:, None] * tri.mean(axis=1)).sum(0)
        tot += a.sum()
    return acc / max(tot, 1e-12)


def fit_camera(meshes: Sequence[trimesh.Trimesh], azimuth: float, elevation: float, up: np.ndarray,
               size: int = DEFAULT_SIZE, fill: float = 0.88, ortho: bool = True, fov_deg: float = 30.0,
               center: np.ndarray | None = None) -> Camera:
    """A camera at the given view whose frame origin is the meshes' surface centroid and whose scale fits them
    into `fill` of the image (for perspective: distance chosen so they fit the field of view)."""
    c = surface_centroid(meshes) if center is None else np.asarray(center, float)
    R = look_rotation(azimuth, elevation, up)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ c
    V = np.concatenate([np.asarray(m.vertices) for m in meshes if len(m.vertices)]) @ R.T - R @ c
    if ortho:
        r = max(float(np.abs(V[:, :2]).max()), 1e-6)
        return Camera(T, size=size, scale=fill * (size / 2) / r, ortho=True)
    f = (size / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    rad = float(np.linalg.norm(V, axis=1).max())
    dist = rad / np.sin(np.deg2rad(fov_deg) / 2 * fill) if fill > 0 else 3 * rad
    T[2, 3] += dist  # camera sits `dist` behind the centroid along its viewing axis
    return Camera(T, size=size, ortho=False, focal=f)


# ------------------------------------------------------------------------------------------ rasteriser

@dataclass
class Buffers:
    depth: np.ndarray         # (S, S) float, inf where empty
    part: np.ndarray          # (S, S) int32, -1 where empty
    tri: np.ndarray           # (S, S) int64 index into face_normals, -1 where empty
    face_normals: np.ndarray  # (T, 3) camera-frame normals, turned towards the camera

    @property
    def normal(self) -> np.ndarray:
        """(S, S, 3) camera-frame normal buffer (zeros where empty)."""
        out = np.zeros(self.tri.shape + (3,), np.float32)
        hit = self.tri >= 0
        out[hit] = self.face_normals[self.tri[hit]]
        return out


def rasterize(meshes: Sequence[trimesh.Trimesh], camera: Camera, part_ids: Sequence[int] | None = None,
              cull: bool | None = None, max_pairs: int = 4_000_000) -> Buffers:
    """Z-buffer the meshes. `cull` drops back faces (default: when every mesh is watertight, so windings agree)."""
    S = camera.size
    if part_ids is None:
        part_ids = list(range(len(meshes)))
    Vs, Fs, Ps = [], [], []
    off = 0
    for m, pid in zip(meshes, part_ids):
        if len(m.faces) == 0:
            continue
        Vs.append(np.asarray(m.vertices, float))
        Fs.append(np.asarray(m.faces, np.int64) + off)
        Ps.append(np.full(len(m.faces), pid, np.int32))
        off += len(m.vertices)
    depth = np.full((S, S), np.inf)
    part = np.full((S, S), -1, np.int32)
    if not Vs:
        return Buffers(depth, part, np.full((S, S), -1, np.int64), np.zeros((0, 3), np.float32))
    if cull is None:
        cull = all(m.is_watertight for m in meshes if len(m.faces))
    V = np.concatenate(Vs) @ camera.T_cam_world[:3, :3].T + camera.T_cam_world[:3, 3]
    F = np.concatenate(Fs)
    P = np.concatenate(Ps)
    tri = V[F]  # (T, 3, 3) camera frame
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nn = np.linalg.norm(n, axis=1)
    ok = nn > 1e-15
    n = n / np.maximum(nn, 1e-15)[:, None]
    uv, z = camera.project(tri.reshape(-1, 3))
    uv = uv.reshape(-1, 3, 2)
    z = z.reshape(-1, 3)
    if camera.ortho:
        view = np.array([0, 0, 1.0])[None, :]
    else:
        view = tri.mean(axis=1)
        view = view / np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
    facing = np.einsum("ij,ij->i", n, np.broadcast_to(view, n.shape))
    if cull:
        ok &= facing < 0
    if not camera.ortho:
        ok &= (z > 1e-4).all(axis=1)
    n = n * np.where(facing > 0, -1.0, 1.0)[:, None]  # turn every normal towards the camera
    uv, z, n, P = uv[ok], z[ok], n[ok], P[ok]
    # pixel-centre bounding boxes
    x0 = np.clip(np.ceil(uv[:, :, 0].min(1) - 0.5), 0, S).astype(np.int64)
    x1 = np.clip(np.floor(uv[:, :, 0].max(1) - 0.5), -1, S - 1).astype(np.int64)
    y0 = np.clip(np.ceil(uv[:, :, 1].min(1) - 0.5), 0, S).astype(np.int64)
    y1 = np.clip(np.floor(uv[:, :, 1].max(1) - 0.5), -1, S - 1).astype(np.int64)
    w = np.maximum(x1 - x0 + 1, 0)
    h = np.maximum(y1 - y0 + 1, 0)
    cnt = w * h
    keep = cnt > 0
    uv, z, n, P, x0, y0, w, cnt = uv[keep], z[keep], n[keep], P[keep], x0[keep], y0[keep], w[keep], cnt[keep]
    # edge functions: lambda_k(p) = A_k x + B_k y + C_k, normalised by the signed area
    a, b, c = uv[:, 0], uv[:, 1], uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    good = np.abs(area) > 1e-12
    area = np.where(good, area, 1.0)

    def coeffs(p, q):  # edge p->q, value at r = cross(q - p, r - p)
        A = -(q[:, 1] - p[:, 1])
        B = q[:, 0] - p[:, 0]
        C = -(A * p[:, 0] + B * p[:, 1])
        return A / area, B / area, C / area

    E = [coeffs(b, c), coeffs(c, a), coeffs(a, b)]  # lambda_a, lambda_b, lambda_c
    A = np.stack([e[0] for e in E], 1)
    B = np.stack([e[1] for e in E], 1)
    C = np.stack([e[2] for e in E], 1)
    # depth is planar per triangle: z = Zx x + Zy y + Z0 (+ a per-part bias: on coplanar faces of two parts the
    # lower id wins everywhere, so there is no z-fighting)
    Zx, Zy, Z0 = (A * z).sum(1), (B * z).sum(1), (C * z).sum(1) + P * 1e-6
    tris = np.flatnonzero(good)
    # scanlines: one (triangle, row) pair per bbox row, then the x-span where all three edge functions are >= 0
    hh = (cnt // np.maximum(w, 1))[tris]
    rt = np.repeat(tris, hh)
    ry = y0[rt] + (np.arange(len(rt)) - np.repeat(np.cumsum(hh) - hh, hh))
    fy = ry + 0.5
    Ar = A[rt]
    rhs = -(B[rt] * fy[:, None] + C[rt])  # need A x >= rhs for each edge
    eps = 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = rhs / Ar
    lo = np.where(Ar > eps, bound, -np.inf).max(1)
    hi = np.where(Ar < -eps, bound, np.inf).min(1)
    flat_bad = ((np.abs(Ar) <= eps) & (rhs > 1e-9)).any(1)
    xs = np.maximum(np.ceil(lo - 0.5 - 1e-7), x0[rt]).astype(np.int64)
    xe = np.minimum(np.floor(hi - 0.5 + 1e-7), x0[rt] + w[rt] - 1).astype(np.int64)
    run = np.where(flat_bad, 0, np.maximum(xe - xs + 1, 0))
    keep = run > 0
    rt, ry, xs, run = rt[keep], ry[keep], xs[keep], run[keep]
    zrow = Zy[rt] * (ry + 0.5) + Z0[rt]
    best_key = np.full(S * S, np.inf)
    best_tri = np.full(S * S, -1, np.int64)
    csum = np.cumsum(run)
    start = 0
    while start < len(rt):  # chunks keep the pixel pairs bounded
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + max_pairs, side="right")), start + 1)
        rk = np.arange(start, stop)
        ck = run[rk]
        ri = np.repeat(rk, ck)
        px = xs[ri] + (np.arange(len(ri)) - np.repeat(np.cumsum(ck) - ck, ck))
        ti = rt[ri]
        zz = zrow[ri] + Zx[ti] * (px + 0.5)
        pix = ry[ri] * S + px
        np.minimum.at(best_key, pix, zz)
        win = zz <= best_key[pix]
        best_tri[pix[win]] = ti[win]
        start = stop
    hit = best_tri >= 0
    depth.reshape(-1)[hit] = best_key[hit]
    part.reshape(-1)[hit] = P[best_tri[hit]]
    return Buffers(depth, part, best_tri.reshape(S, S), n.astype(np.float32))


def edges_from_buffers(buf: Buffers, crease_deg: float = 50.0, depth_jump: float | None = None) -> np.ndarray:
    """Bool (S, S) line mask from id, normal and depth discontinuities (marks the nearer pixel)."""
    part, depth, tri = buf.part, buf.depth, buf.tri
    S = part.shape[0]
    fg = part >= 0
    if depth_jump is None:
        d = depth[fg]
        depth_jump = 0.05 * float(d.max() - d.min()) + 1e-6 if d.size else 1.0
    cos_t = np.cos(np.deg2rad(crease_deg))
    fn = buf.face_normals
    edge = np.zeros((S, S), bool)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # pairs (p, q) with q = p + (dy, dx)
        ys, yq = slice(0, S - dy), slice(dy, S)
        if dx >= 0:
            xs, xq = slice(0, S - dx), slice(dx, S)
        else:
            xs, xq = slice(-dx, S), slice(0, S + dx)
        pa, pb = part[ys, xs], part[yq, xq]
        da, db = depth[ys, xs], depth[yq, xq]
        ta, tb = tri[ys, xs], tri[yq, xq]
        diff = pa != pb
        a_front = da <= db  # background has depth inf
        mark_a = diff & a_front
        mark_b = diff & ~a_front
        # within one part, only where the triangle changes: a crease or a depth jump (self-occlusion)
        iy, ix = np.nonzero(~diff & (pa >= 0) & (ta != tb))
        if len(iy):
            na, nb = fn[ta[iy, ix]], fn[tb[iy, ix]]
            crease = (na * nb).sum(1) < cos_t
            jump = np.abs(da[iy, ix] - db[iy, ix]) > depth_jump
            front = a_front[iy, ix]
            mark_a[iy, ix] |= crease | (jump & front)
            mark_b[iy, ix] |= jump & ~front
        edge[ys, xs] |= mark_a
        edge[yq, xq] |= mark_b
    return edge


def default_line_width(size: int) -> int:
    return max(1, int(round(size / 300)))


def draw_lines(buf: Buffers, line_width: int | None = None, crease_deg: float = 50.0) -> np.ndarray:
    """uint8 (S, S) drawing: 0 (black) lines on 255 (white)."""
    edge = edges_from_buffers(buf, crease_deg=crease_deg)
    lw = default_line_width(buf.part.shape[0]) if line_width is None else line_width
    if lw > 1:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((lw, lw), np.uint8)) > 0
    return np.where(edge, 0, 255).astype(np.uint8)


def render_meshes(meshes: Sequence[trimesh.Trimesh], camera: Camera, part_ids: Sequence[int] | None = None,
                  line_width: int | None = None, crease_deg: float = 50.0) -> np.ndarray:
    """Line drawing of meshes (item frame) from `camera`."""
    return draw_lines(rasterize(meshes, camera, part_ids), line_width=line_width, crease_deg=crease_deg)


def item_camera(item: Item, parts: Sequence[int] | None = None, seed: int = 0, size: int = DEFAULT_SIZE,
                ortho: bool = True, fill: float = 0.88) -> Camera:
    """A camera from the paper's distribution (deterministic per seed), fitted to the chosen parts."""
    parts = list(range(item.parts_ct)) if parts is None else list(parts)
    az, el = sample_view(np.random.default_rng(seed))
    return fit_camera([item.meshes[i] for i in parts], az, el, item.up, size=size, ortho=ortho, fill=fill)


def render_item(item: Item, parts: Sequence[int] | None = None, camera: Camera | None = None, seed: int = 0,
                size: int = DEFAULT_SIZE, line_width: int | None = None) -> np.ndarray:
    """Line drawing of `parts` of an item (all by default) in their assembled pose."""
    parts = list(range(item.parts_ct)) if parts is None else list(parts)
    cam = camera or item_camera(item, parts, seed=seed, size=size)
    return render_meshes([item.meshes[i] for i in parts], cam, part_ids=parts, line_width=line_width)


# ------------------------------------------------------------------------------------------ manual pages

PAGE_SIZE = (794, 1123)  # (height, width), the IKEA-Manual page raster


def _paste_centered(page: np.ndarray, img: np.ndarray, top: int) -> None:
    H, W = page.shape
    h, w = img.shape
    x = (W - w) // 2
    page[top:top + h, x:x + w] = np.minimum(page[top:top + h, x:x + w], img)


def render_cover(item: Item, seed: int = 0, page_size: tuple[int, int] = PAGE_SIZE, title: str | None = None) -> np.ndarray:
    """Cover page: the finished item and its name."""
    H, W = page_size
    page = np.full((H, W), 255, np.uint8)
    s = int(min(H * 0.8, W * 0.8))
    _paste_centered(page, render_item(item, seed=seed, size=s), int(H * 0.15))
    cv2.putText(page, (title or item.name).upper(), (int(W * 0.06), int(H * 0.1)), cv2.FONT_HERSHEY_SIMPLEX,
                H / 500, 0, max(2, H // 300), cv2.LINE_AA)
    return page


def step_drawing(item: Item, comps: Sequence[Sequence[int]], seed: int = 0, size: int = DEFAULT_SIZE,
                 explode: float = 0.0) -> tuple[np.ndarray, Camera, list[tuple[np.ndarray, np.ndarray]]]:
    """One step drawn from the seed's view: the components in assembled pose, or with `explode` > 0 the
    components other than the largest (the base) pulled away from it by `explode` x the step's size.

    Returns the drawing, its camera and, per moved component, (pixel where it is drawn, pixel where it goes).
    """
    parts = sorted(p for c in comps for p in c)
    areas = [sum(float(item.meshes[p].area) for p in c) for c in comps]
    base = int(np.argmax(areas))
    joined = [item.meshes[p] for p in parts]
    c_all = surface_centroid(joined)
    c_base = surface_centroid([item.meshes[p] for p in comps[base]])
    lo = np.min([m.bounds[0] for m in joined], axis=0)
    hi = np.max([m.bounds[1] for m in joined], axis=0)
    span = float(np.linalg.norm(hi - lo))
    meshes, ids, moves = [], [], []
    for k, c in enumerate(comps):
        shift = np.zeros(3)
        cc = surface_centroid([item.meshes[p] for p in c])
        if explode > 0 and k != base:
            d = cc - c_base
            d = d / n if (n := np.linalg.norm(d)) > 1e-6 else item.up
            shift = explode * span * d
            moves.append((cc + shift, cc))
        for p in c:
            m = item.meshes[p]
            meshes.append(trimesh.Trimesh(m.vertices + shift, m.faces, process=False) if explode > 0 else m)
            ids.append(p)
    az, el = sample_view(np.random.default_rng(seed))
    cam = fit_camera(meshes, az, el, item.up, size=size, center=c_all if explode <= 0 else None)
    img = render_meshes(meshes, cam, part_ids=ids)
    pix = [(cam.project_world(a[None])[0][0], cam.project_world(b[None])[0][0]) for a, b in moves]
    return img, cam, pix


def render_step_page(item: Item, step_index: int, seed: int = 0, page_size: tuple[int, int] = PAGE_SIZE,
                     steps: list[list[list[int]]] | None = None, explode: float = 0.3) -> np.ndarray:
    """Step page: the step's components, the new ones pulled away from the base with arrows to where they go
    (`explode` = 0 draws the joined result), all from the item's one manual view, and a step-number box."""
    steps = steps if steps is not None else item.tree_steps()
    comps = steps[step_index]
    H, W = page_size
    page = np.full((H, W), 255, np.uint8)
    s = int(min(H * 0.85, W * 0.85))
    img, _, moves = step_drawing(item, comps, seed=seed, size=s, explode=explode)
    top = int(H * 0.1)
    _paste_centered(page, img, top)
    ox = (W - s) // 2
    for a, b in moves:  # arrow from the drawn component towards its place, stopping short of both
        a2, b2 = a + 0.25 * (b - a), a + 0.75 * (b - a)
        if np.linalg.norm(b2 - a2) > 8:
            cv2.arrowedLine(page, (int(a2[0]) + ox, int(a2[1]) + top), (int(b2[0]) + ox, int(b2[1]) + top), 0,
                            max(1, H // 400), cv2.LINE_AA, tipLength=0.2)
    bw = int(H * 0.09)
    x0, y0 = int(W * 0.04), int(H * 0.04)
    cv2.rectangle(page, (x0, y0), (x0 + bw, y0 + bw), 0, max(2, H // 300))
    txt = str(step_index + 1)
    scale = bw / 45
    (tw, th), _ = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, scale, max(2, H // 250))
    cv2.putText(page, txt, (x0 + (bw - tw) // 2, y0 + (bw + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, 0,
                max(2, H // 250), cv2.LINE_AA)
    return page


def render_manual(item: Item, out_dir: str | Path, seed: int = 0, page_size: tuple[int, int] = PAGE_SIZE,
                  explode: float = 0.3) -> list[Path]:
    """Write `cover.png` and `step_K.png` (K = 1..) for the item's tree steps; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "cover.png"]
    cv2.imwrite(str(paths[0]), render_cover(item, seed=seed, page_size=page_size))
    steps = item.tree_steps()
    for k in range(len(steps)):
        p = out / f"step_{k + 1}.png"
        cv2.imwrite(str(p), render_step_page(item, k, seed=seed, page_size=page_size, steps=steps, explode=explode))
        paths.append(p)
    return paths


def sample_sheet(path: str | Path, items: Sequence[Item] | None = None, seed: int = 0, per_row: int = 4,
                 size: int = 256) -> Path:
    """A PNG grid: one row per item (default one per family), its cover view then random step views."""
    from .generator import FAMILIES, generate_item  # local: the generator imports nothing from here

    items = list(items) if items is not None else [generate_item(f, seed) for f in FAMILIES]
    rng = np.random.default_rng(seed)
    rows = []
    for it in items:
        tiles = [render_item(it, seed=seed, size=size)]
        steps = it.tree_steps()
        for k in range(per_row - 1):
            comps = steps[int(rng.integers(0, len(steps)))] if steps and k % 2 == 0 else None
            parts = sorted(p for c in comps for p in c) if comps else None
            tiles.append(render_item(it, parts=parts, seed=int(rng.integers(1 << 30)), size=size))
        row = np.concatenate([np.pad(t, 2, constant_values=180) for t in tiles], axis=1)
        cv2.putText(row, it.name, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 0, 1, cv2.LINE_AA)
        rows.append(row)
    sheet = np.concatenate(rows, axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet)
    return path
