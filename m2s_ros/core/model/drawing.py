"""Step poses decided against the drawing (analysis-by-synthesis): the network proposes, the drawing decides.

    est = DrawingPoseEstimator(network=PoseEstimator.load())     # method "ours"; network=None: method "search"
    poses = est.estimate(image, clouds, equiv, meshes=meshes)    # same as PoseEstimator.estimate, plus meshes
    poses[i].T_cam_canon, poses[i].T_mesh_canon, poses[i].confidence (0..1)

`meshes[i]`: the trimesh.Trimesh list of component i, in the SAME frame as clouds[i]. Nothing about a component's
placement relative to the others is read from it: every component is canonicalised by PCA of its cloud first, and
only its shape in that frame is used. Without meshes, a component's convex hull stands in.

The method (docs/pose_model.md), for an orthographic line drawing from our renderer or the paper's:
1. *View.* Furniture parts are boxes and sticks aligned with the item's axes, so the drawing's lines run along the
   projections of three axes. A Hough histogram of line angles fixes the view (azimuth, elevation) up to the
   quarter turns that each component's orientation absorbs.
2. *Hypotheses.* Per component: its box frame (dominant face normals) under the 24 axis-aligned turns, less its
   symmetries, plus the network's rotation when a network is given. Templates are the component's visible edges.
3. *Global placement.* Chamfer template matching (cv2.matchTemplate on an ink-proximity map) gives each
   hypothesis's best image position; the scale (pixels per metre) is searched on the largest component, and the
   arrangement is built greedily, largest first, each component claiming the lines it explains.
4. *Depth from contacts.* The drawing shows nothing along the viewing axis; every component touches another, so its
   depth is where its depth buffer meets its neighbour's (in front or behind, chosen by which one's lines the
   drawing shows where they overlap).
5. *Refinement.* Levenberg-Marquardt (scipy least_squares, Huber) on edge correspondences between the full
   hidden-line render and the drawing, matched both ways with a shrinking gate; kept only when the render score
   drops.
6. *Confidence.* Per component: the share of its rendered lines that the drawing has, times the share of the
   drawing's ink that the render explains.
"""
from __future__ import annotations

import itertools
import time
import logging
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from m2s_ros.core.furniture.render import Camera, look_rotation, rasterize, edges_from_buffers
from m2s_ros.core.geometry import canonicalize, invert, transform_points

from .inference import ComponentPose, PoseEstimator

log = logging.getLogger(__name__)

METHODS = ("ours", "network", "search")
GATE = 1.5          # px: a template point within this of ink is an inlier
OUTLIER_COST = 0.35  # template length off ink costs this much of an inlier (occluded lines are off ink)
MAX_SIZE = 256       # px: larger drawings are resized to this (the lines' positions, not their width, matter)
ORIENT_PX = 3.0      # px a unit of doubled-angle orientation difference counts as, when matching edges to ink
REFINE_GATES = (8.0, 6.0, 4.0, 3.0, 3.0, 2.0, 2.0, 2.0)  # px: correspondence gates of the joint refinement
FINE_GATES = (4.0, 3.0, 2.0, 2.0, 1.5, 1.5)  # px: the last refinement's gates, on the drawing at full size
FREE_MARGIN = 0.02   # F-measure a refinement with each part turned alone must gain over parts turned together
JUMP_MARGIN = 0.02   # F-measure below the best refined arrangement at which another is not tried further
BUDGET_S = 180.0     # CPU s of one estimate after which the search stops widening (DrawingPoseEstimator.budget_s)
DOUBLED_GAIN = 0.005  # F-measure a shown component must add to the render not to be taken for doubling another
DOUBLED_LOSS = 0.01  # F-measure a doubling component's completion may cost (its lines were the other's anyway)
TIE_F1 = 0.002       # F-measure within which two completions of a doubling part tie (the one apart from copies wins)


def axis_turns() -> np.ndarray:
    """The 24 proper rotations that permute and flip the coordinate axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.array(out)


TURNS = axis_turns()


def box_frame(mesh: trimesh.Trimesh) -> np.ndarray:
    """R_canon_box: an orthogonal frame along the mesh's dominant face normals (area-weighted, sign-free).

    For parts made of boxes and cylinders this frame is aligned with the item's axes, the PCA frame is not always
    (a seat with one leg)."""
    n = np.asarray(mesh.face_normals, float)
    a = np.asarray(mesh.area_faces, float)
    n = n * np.where(n[:, np.argmax(np.abs(n).sum(0))] < 0, -1.0, 1.0)[:, None]
    # cluster normals by direction: accumulate area of all faces within 3 degrees of each face's normal
    key = np.round(n * 40).astype(int)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    area = np.bincount(inv, weights=a)
    mean = np.zeros((len(area), 3))
    np.add.at(mean, inv, n * a[:, None])
    mean /= np.linalg.norm(mean, axis=1, keepdims=True) + 1e-12
    order = np.argsort(-area)
    a1 = mean[order[0]]
    a2 = None
    for k in order[1:]:
        if abs(mean[k] @ a1) < 0.1:
            a2 = mean[k] - (mean[k] @ a1) * a1
            break
    if a2 is None:  # no second face direction: any perpendicular (the shape is round about a1)
        a2 = np.cross(a1, np.eye(3)[np.argmin(np.abs(a1))])
    a2 /= np.linalg.norm(a2)
    return np.stack([a1, a2, np.cross(a1, a2)], axis=1)


@dataclass
class Component:
    mesh: trimesh.Trimesh            # in the canonical frame
    T_in_canon: np.ndarray           # T_input_canon (from PCA of the cloud)
    equiv: int
    area: float = 0.0
    rotations: list[np.ndarray] = field(default_factory=list)  # R_cam_canon hypotheses, set per view
    parts: list[trimesh.Trimesh] = field(default_factory=list)  # its parts, in the canonical frame


def _edge_graph(mesh: trimesh.Trimesh, crease_deg: float = 50.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(edges (E, 2) vertex ids, their two faces (E, 2) (-1 for a boundary), crease flag (E,))."""
    adj = mesh.face_adjacency
    edges = mesh.face_adjacency_edges
    crease = mesh.face_adjacency_angles > np.deg2rad(crease_deg)
    faces = adj
    # boundary edges (non-watertight meshes) are always lines
    e_all = mesh.edges_sorted
    uniq, counts = np.unique(e_all, axis=0, return_counts=True)
    border = uniq[counts == 1]
    if len(border):
        edges = np.concatenate([edges, border])
        faces = np.concatenate([faces, -np.ones((len(border), 2), int)])
        crease = np.concatenate([crease, np.ones(len(border), bool)])
    return edges, faces, crease


class EdgeModel:
    """Visible-edge samples of one component under a rotation (convex rule: a crease with a front face, or a
    silhouette between a front and a back face). Exact for convex parts; the final render handles the rest."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.V = np.asarray(mesh.vertices, float)
        self.N = np.asarray(mesh.face_normals, float)
        self.edges, self.faces, self.crease = _edge_graph(mesh)

    def points(self, R: np.ndarray, spacing: float) -> np.ndarray:
        """(K, 3) points (canonical frame) on the edges visible under R_cam_canon, `spacing` metres apart."""
        fz = self.N @ R[2]  # camera z of each face normal; < 0 faces the camera
        f0, f1 = self.faces[:, 0], self.faces[:, 1]
        front0 = np.where(f0 >= 0, fz[np.maximum(f0, 0)] < -1e-6, True)
        front1 = np.where(f1 >= 0, fz[np.maximum(f1, 0)] < -1e-6, True)
        vis = (self.crease & (front0 | front1)) | (front0 != front1)
        e = self.edges[vis]
        if len(e) == 0:
            return np.zeros((0, 3))
        a, b = self.V[e[:, 0]], self.V[e[:, 1]]
        # only the edge's extent across the image matters for sampling density
        L = np.linalg.norm(((b - a) @ R.T)[:, :2], axis=1)
        n = np.maximum(1, np.ceil(L / spacing)).astype(int)
        idx = np.repeat(np.arange(len(e)), n)
        t = (np.arange(len(idx)) - np.repeat(np.cumsum(n) - n, n) + 0.5) / np.repeat(n, n)
        return a[idx] + (b[idx] - a[idx]) * t[:, None]


def gauss_newton_huber(resid, jac, x0: np.ndarray, iters: int = 8, delta: float = 1.0, damping: float = 1e-3
                       ) -> np.ndarray:
    """Huber-weighted Gauss-Newton (IRLS) with Levenberg damping.

    Written here because scipy's least_squares takes a dense SVD of the whole Jacobian each step (0.4 s for the
    ~8000 x 31 systems of a step); the normal equations of 31 unknowns cost microseconds."""
    x = x0.copy()
    r = resid(x)
    cost = None
    for _ in range(iters):
        J = jac(x)
        a = np.abs(r)
        w = np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12))
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        H[np.diag_indices_from(H)] *= 1 + damping
        H[np.diag_indices_from(H)] += 1e-9
        dx = -np.linalg.solve(H, g)
        xn = x + dx
        rn = resid(xn)
        an = np.abs(rn)
        cn = float(np.where(an <= delta, 0.5 * an**2, delta * (an - 0.5 * delta)).sum())
        c0 = float(np.where(a <= delta, 0.5 * a**2, delta * (a - 0.5 * delta)).sum()) if cost is None else cost
        if cn > c0:
            damping *= 10
            if damping > 1e4:
                break
            continue
        x, r, cost = xn, rn, cn
        damping = max(damping / 3, 1e-6)
        if np.abs(dx).max() < 1e-6:
            break
    return x


# ------------------------------------------------------------------------------------------ the drawing

@dataclass
class Drawing:
    ink: np.ndarray        # bool (S, S)
    prox: np.ndarray       # float (S, S): 1 on ink, falling to 0 at GATE * 2 px
    ink_pts: np.ndarray    # (M, 2) pixel (u, v) of ink
    tree: cKDTree | None
    size: int
    orient: np.ndarray | None = None   # (M, 2) doubled-angle line orientation at each ink point
    otree: cKDTree | None = None       # over (u, v, ORIENT_PX * orient)

    @classmethod
    def from_image(cls, image: np.ndarray, max_size: int = MAX_SIZE) -> "Drawing":
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_BGR2GRAY)
        img = img.astype(np.uint8)
        if img.shape[0] != img.shape[1]:  # pad to square around the centre (drawings are square)
            S = max(img.shape)
            pad = np.full((S, S), 255, np.uint8)
            y0, x0 = (S - img.shape[0]) // 2, (S - img.shape[1]) // 2
            pad[y0:y0 + img.shape[0], x0:x0 + img.shape[1]] = img
            img = pad
        ink = img < 128
        if img.shape[0] > max_size:  # thin lines survive an area resize as grey: keep anything darker than paper
            img = cv2.resize(img, (max_size, max_size), interpolation=cv2.INTER_AREA)
            ink = img < 225
        dt = cv2.distanceTransform((~ink).astype(np.uint8), cv2.DIST_L2, 3)
        prox = np.clip(1.0 - (dt - GATE) / GATE, 0.0, 1.0).astype(np.float32) if ink.any() else np.zeros_like(dt)
        v, u = np.nonzero(ink)
        pts = np.stack([u + 0.5, v + 0.5], axis=1).astype(float)
        orient = line_orientation(ink)[v, u]
        return cls(ink, prox, pts, cKDTree(pts) if len(pts) else None, img.shape[0], orient,
                   cKDTree(np.hstack([pts, ORIENT_PX * orient])) if len(pts) else None)


def line_orientation(mask: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """(H, W, 2): each pixel's line orientation as a doubled-angle unit vector (cos 2a, sin 2a) of the structure
    tensor, so that a line and its reverse agree; (0, 0) where there is no structure."""
    img = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma)
    c, d = jxx - jyy, 2.0 * jxy
    n = np.sqrt(c * c + d * d)
    return np.dstack([c, d]) / np.maximum(n, 1e-9)[..., None]


def line_angles(drawing: Drawing) -> tuple[np.ndarray, np.ndarray]:
    """Angles (radians, [0, pi)) and lengths of the drawing's straight line segments."""
    ink = drawing.ink.astype(np.uint8) * 255
    S = drawing.size
    segs = cv2.HoughLinesP(ink, 1, np.pi / 360, threshold=max(8, S // 32), minLineLength=max(6, S // 40),
                           maxLineGap=2)
    if segs is None:
        return np.zeros(0), np.zeros(0)
    s = segs.reshape(-1, 4).astype(float)
    d = s[:, 2:] - s[:, :2]
    return np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi), np.linalg.norm(d, axis=1)


def view_rotation(azimuth: float, elevation: float) -> np.ndarray:
    """R_cam_item for an item whose up axis is z (the frame the turns are taken in)."""
    return look_rotation(azimuth, elevation, np.array([0.0, 0.0, 1.0]))


def estimate_views(drawing: Drawing, top: int = 3) -> list[tuple[float, float, float]]:
    """(azimuth, elevation, score) of the views whose projected item axes best explain the line angles."""
    ang, length = line_angles(drawing)
    if len(ang) == 0:
        return [(np.deg2rad(45.0), np.deg2rad(45.0), 0.0)]
    az = np.deg2rad(np.arange(25.0, 65.01, 1.0))
    el = np.deg2rad(np.arange(20.0, 70.01, 1.0))
    A, E = np.meshgrid(az, el, indexing="ij")
    # image directions of the item's x, y and z axes: columns of R[:2]
    ca, sa, ce, se = np.cos(A), np.sin(A), np.cos(E), np.sin(E)
    # look_rotation for up = z: camera x = (-sin a, cos a, 0); camera y = (ce ca, ce sa, -se) (image down)
    dirs = [np.arctan2(ce * ca, -sa), np.arctan2(ce * sa, ca), np.full_like(A, np.pi / 2)]
    tol = np.deg2rad(2.5)
    score = np.zeros_like(A)
    for d in dirs:
        diff = np.abs(np.mod(ang[None, None, :] - np.mod(d, np.pi)[..., None] + np.pi / 2, np.pi) - np.pi / 2)
        score += (length[None, None, :] * (diff < tol)).sum(-1)
    score /= length.sum()
    out: list[tuple[float, float, float]] = []
    for i in np.argsort(-score, axis=None):
        a, e = np.unravel_index(i, score.shape)
        if all(abs(az[a] - o[0]) > np.deg2rad(4) or abs(el[e] - o[1]) > np.deg2rad(4) for o in out):
            out.append((float(az[a]), float(el[e]), float(score[a, e])))
        if len(out) >= top:
            break
    return out


# ------------------------------------------------------------------------------------------ matching

@dataclass
class Placement:
    comp: int
    R: np.ndarray        # R_cam_canon
    uv: np.ndarray       # pixel of the canonical origin
    score: float
    pts3: np.ndarray     # template edge points (canonical frame)


class Correlator:
    """Chamfer template matching of many point templates against one map at once (batched FFT correlation).

    A template is a set of 2D pixel offsets from its origin; its score at an origin pixel is the summed map value
    under its points; the map is zero-padded by half its size so that templates may hang over the border."""

    def __init__(self, prox: np.ndarray):
        from scipy import fft
        self.fft = fft
        S = prox.shape[0]
        self.S = S
        self.N = 2 * S
        pad = np.zeros((self.N, self.N), np.float32)
        pad[:S, :S] = prox
        self.F = fft.rfft2(pad)

    def best(self, templates: Sequence[np.ndarray]) -> list[tuple[float, np.ndarray]]:
        """[(score, origin uv)] per template: score = inlier length - OUTLIER_COST * outlier length (pixels)."""
        N, S = self.N, self.S
        out: list[tuple[float, np.ndarray]] = []
        batch = np.zeros((len(templates), N, N), np.float32)
        totals = np.zeros(len(templates))
        for i, p in enumerate(templates):
            q = np.floor(p).astype(int) % N  # circular offsets; the padding keeps wrapped points off the ink
            np.add.at(batch[i], (q[:, 1], q[:, 0]), 1.0)
            totals[i] = len(p)
        T = self.fft.rfft2(batch, axes=(1, 2))
        corr = self.fft.irfft2(self.F[None] * np.conj(T), s=(N, N), axes=(1, 2))
        corr = corr[:, :S, :S]  # origins inside the image only
        flat = corr.reshape(len(templates), -1)
        k = np.argmax(flat, axis=1)
        for i in range(len(templates)):
            mx = float(flat[i, k[i]])
            v, u = divmod(int(k[i]), S)
            out.append(((1 + OUTLIER_COST) * mx - OUTLIER_COST * totals[i], np.array([u, v], float)))
        return out


def fit_single(drawing: Drawing, model: EdgeModel, R: np.ndarray, uv: np.ndarray, s: float,
               gates: Sequence[float] = (6.0, 4.0, 3.0, 2.0)) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One component's rotation, image position and the scale, refined on its visible edges -> nearest ink.

    Returns (R, uv, s, score), score = inlier length - OUTLIER_COST * outlier length (pixels) at the end."""
    R, uv, s = R.copy(), np.asarray(uv, float).copy(), float(s)
    for gate in gates:
        X = model.points(R, 1.0 / s)
        if len(X) < 6:
            break
        p = (X @ R.T)[:, :2] * s + uv
        d, j = drawing.tree.query(p, distance_upper_bound=gate)
        m = np.isfinite(d)
        if m.sum() < 6:
            break
        Xm, Q = X[m], drawing.ink_pts[j[m]]

        def resid(x, Xm=Xm, Q=Q):
            q = Xm @ (Rotation.from_rotvec(x[:3]).as_matrix() @ R).T
            return ((q[:, :2] * (s * np.exp(x[5])) + uv + x[3:5]) - Q).ravel()

        def jac(x, Xm=Xm):
            sc = s * np.exp(x[5])
            q = Xm @ (Rotation.from_rotvec(x[:3]).as_matrix() @ R).T
            J = np.zeros((len(Xm), 2, 6))
            J[:, 0, 1], J[:, 0, 2] = sc * q[:, 2], -sc * q[:, 1]
            J[:, 1, 0], J[:, 1, 2] = -sc * q[:, 2], sc * q[:, 0]
            J[:, 0, 3] = J[:, 1, 4] = 1.0
            J[:, 0, 5], J[:, 1, 5] = q[:, 0] * sc, q[:, 1] * sc
            return J.reshape(2 * len(Xm), 6)

        x = gauss_newton_huber(resid, jac, np.zeros(6))
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R
        uv = uv + x[3:5]
        s = s * float(np.exp(x[5]))
    X = model.points(R, 1.0 / s)
    p = (X @ R.T)[:, :2] * s + uv
    d, _ = drawing.tree.query(p, distance_upper_bound=GATE + 1e-6)
    inl = float(np.isfinite(d).sum())
    return R, uv, s, (1 + OUTLIER_COST) * inl - OUTLIER_COST * len(p)


class DrawingPoseEstimator:
    """Hypotheses (network + discrete search), render-and-compare scoring, refinement, depth from contacts."""

    def __init__(self, network: PoseEstimator | None = None, *, search: bool = True, seed: int = 0,
                 work_size: int = 96, n_scales: int = 28, refine_iters: int = len(REFINE_GATES),
                 restarts: int = 2, restart_below: float = 0.9, restart_jitter: float = 1e-4,
                 fine_size: int = 576, budget_s: float | None = BUDGET_S):
        self.network = network
        self.search = search
        # multi-start: the search is not convex, and a 10 um change of a cloud can turn a 0.92 answer into a 0.51
        # one (the main job's step 2); below `restart_below` it starts again from jittered clouds and keeps the answer
        # whose weakest component the drawing confirms best
        self.restarts, self.restart_below, self.restart_jitter = restarts, restart_below, restart_jitter
        # CPU seconds of one estimate after which it stops widening its search (no second view, no jumps for a
        # runner-up, no restart) and finishes the best arrangement so far: the box's seed-16 step 2 took 963 s
        self.budget_s = budget_s
        self._t0 = 0.0
        self.method = "ours" if network is not None else "search"
        self.seed = seed
        self.work_size = work_size
        self.n_scales = n_scales
        self.refine_iters = refine_iters
        self.fine_size = fine_size
        self.last_debug: dict = {}

    # -- inputs
    def _components(self, clouds: Sequence[np.ndarray], equiv: Sequence[int] | None,
                    meshes: Sequence[Sequence[trimesh.Trimesh]] | None) -> list[Component]:
        out = []
        for i, c in enumerate(clouds):
            pts = np.asarray(c, float)
            _, T = canonicalize(pts)
            if meshes is not None and meshes[i]:
                m = trimesh.util.concatenate([mm.copy() for mm in meshes[i]]) if len(meshes[i]) > 1 \
                    else meshes[i][0].copy()
            else:
                m = trimesh.convex.convex_hull(pts)
            m = trimesh.Trimesh(transform_points(invert(T), np.asarray(m.vertices, float)),
                                np.asarray(m.faces), process=False)
            parts = [trimesh.Trimesh(transform_points(invert(T), np.asarray(mm.vertices, float)),
                                     np.asarray(mm.faces), process=False) for mm in meshes[i]] \
                if meshes is not None and meshes[i] else [m]
            out.append(Component(m, T, int(equiv[i]) if equiv is not None else i, float(m.area), parts=parts))
        return out

    def _orientations(self, comp: Component, R_view: np.ndarray, extra: Sequence[np.ndarray] = ()) -> list[np.ndarray]:
        """R_cam_canon hypotheses: the view times the axis turns of the box frame, less shape symmetries."""
        B = box_frame(comp.mesh)          # R_canon_box
        V = np.asarray(comp.mesh.vertices, float)
        ext = float(np.ptp(V, axis=0).max()) + 1e-9
        tree = cKDTree(V)
        keep: list[np.ndarray] = []
        seen: list[np.ndarray] = []
        for P in TURNS:
            R = R_view @ P @ B.T          # R_cam_canon: box axes -> item axes by P -> camera
            # a turn that maps the shape onto itself gives the same drawing: keep one
            dup = False
            for Rk in seen:
                Vd = V @ (Rk.T @ R).T     # vertices under the relative rotation
                if tree.query(Vd)[0].max() < 0.02 * ext:
                    dup = True
                    break
            if not dup:
                seen.append(R)
                keep.append(R)
        return keep + list(extra)

    # -- main
    def estimate(self, image: np.ndarray, clouds: Sequence[np.ndarray], equiv: Sequence[int] | None = None,
                 meshes: Sequence[Sequence[trimesh.Trimesh]] | None = None) -> list[ComponentPose]:
        """Poses of the components in the drawing's camera frame, each with the drawing's confidence."""
        self._t0 = time.process_time()
        best = self._estimate_once(image, clouds, equiv, meshes)
        debug = self.last_debug
        rng = np.random.default_rng(self.seed)
        for _ in range(self.restarts):
            if min(p.confidence for p in best) >= self.restart_below or self._over_budget("restart"):
                break
            jittered = [np.asarray(c, float) + rng.normal(0.0, self.restart_jitter, np.shape(c)) for c in clouds]
            again = self._estimate_once(image, jittered, equiv, meshes)
            if min(p.confidence for p in again) > min(p.confidence for p in best):
                best, debug = again, self.last_debug
        self.last_debug = debug  # the kept answer's (its scale: what an evaluation scores it at)
        return best

    def _estimate_once(self, image: np.ndarray, clouds: Sequence[np.ndarray], equiv: Sequence[int] | None = None,
                       meshes: Sequence[Sequence[trimesh.Trimesh]] | None = None) -> list[ComponentPose]:
        PoseEstimator._check_inputs(image, clouds, equiv)
        self.last_debug = {}
        comps = self._components(clouds, equiv, meshes)
        drawing = Drawing.from_image(image)
        net = self.network.estimate(image, clouds, equiv) if self.network is not None else None
        if drawing.tree is None or not self.search:
            return self._fallback(comps, net)
        arrangements: list[dict] = []
        for az, el, vscore in estimate_views(drawing, top=2):
            if arrangements and max(a["score"] for a in arrangements) > 0.97:
                break  # the first view already explains the drawing
            if arrangements and self._over_budget("second view"):
                break
            R_view = view_rotation(az, el)
            for c_ix, c in enumerate(comps):
                extra = [net[c_ix].T_cam_canon[:3, :3]] if net is not None else []
                c.rotations = self._orientations(c, R_view, extra)
            arrangements += self._solve(drawing, comps)
        best = None
        arrangements.sort(key=lambda x: -x["score"])
        refined = []
        for sol in arrangements[:2]:
            rotations = sol["rotations"]
            for c, rots in zip(comps, rotations):
                c.rotations = rots
            sol = self._refine(drawing, comps, sol)
            if sol["score"] < 0.97:
                sol = self._reseat(drawing, comps, sol)
            refined.append((self._swap_alike(drawing, comps, sol), rotations))
        top = max((r[0]["score"] for r in refined), default=0.0)
        for sol, rotations in refined:
            # the jumps between minima (half the CPU of a step) only for an arrangement that may still win
            if sol["score"] < top - JUMP_MARGIN or (best is not None and self._over_budget("runner-up")):
                continue
            for c, rots in zip(comps, rotations):
                c.rotations = rots
            sol = self._rescaled(drawing, comps, sol)
            sol = self._thickness_moves(drawing, comps, sol)
            sol = self._complete(drawing, comps, sol)
            sol = self._symmetrize(drawing, comps, sol)
            log.debug("arrangement: F1 %.3f", sol["score"])
            if best is None or sol["score"] > best["score"]:
                best = sol
        if best is None:
            return self._fallback(comps, net)
        best = self._refine_fine(image, drawing, comps, best)
        self.last_debug = best
        out = []
        for k, c in enumerate(comps):
            T = np.eye(4)
            T[:3, :3] = best["R"][k]
            T[:3, 3] = best["t"][k]
            out.append(ComponentPose(T_cam_canon=T, T_mesh_canon=c.T_in_canon, confidence=float(best["conf"][k])))
        return out

    def _over_budget(self, skipped: str) -> bool:
        """Has this estimate used its CPU budget? (logged with what is skipped for it)"""
        used = time.process_time() - self._t0
        if self.budget_s is None or used <= self.budget_s:
            return False
        log.info("pose search over its budget (%.0f of %.0f CPU s): %s skipped", used, self.budget_s, skipped)
        return True

    def _fallback(self, comps: list[Component], net: list[ComponentPose] | None) -> list[ComponentPose]:
        if net is not None:
            return [ComponentPose(p.T_cam_canon, p.T_mesh_canon, confidence=0.0) for p in net]
        return [ComponentPose(np.eye(4), c.T_in_canon, confidence=0.0) for c in comps]

    # -- global stage
    def _scale_range(self, drawing: Drawing, comps: list[Component]) -> np.ndarray:
        v, u = np.nonzero(drawing.ink)
        ext_px = max(float(np.ptp(u)), float(np.ptp(v)), 4.0)
        diam = [float(np.linalg.norm(np.ptp(np.asarray(c.mesh.vertices), axis=0))) for c in comps]
        lo = ext_px / max(sum(diam), 1e-6)
        hi = ext_px / max(0.3 * max(diam), 1e-6)
        return np.geomspace(lo, hi, self.n_scales)

    def _solve(self, drawing: Drawing, comps: list[Component]) -> list[dict]:
        S = drawing.size
        f = min(1.0, self.work_size / S)
        prox_w = cv2.resize(drawing.prox, (int(round(S * f)),) * 2, interpolation=cv2.INTER_AREA) if f < 1 \
            else drawing.prox
        models = [EdgeModel(c.mesh) for c in comps]
        order = sorted(range(len(comps)), key=lambda k: -comps[k].area)
        first = order[0]
        # scale: the largest component alone, every orientation, a log grid
        scales = self._scale_range(drawing, comps)
        corr = Correlator(prox_w)
        cand = []
        for s in scales:
            sw = s * f
            hyp = []
            for R in comps[first].rotations:
                p3 = models[first].points(R, 1.0 / sw)
                if len(p3) >= 3:
                    hyp.append((R, (p3 @ R.T)[:, :2] * sw))
            cand += [(sc, s, R, uv / f) for (R, _), (sc, uv) in zip(hyp, corr.best([h[1] for h in hyp]))]
        if not cand:
            return []
        cand.sort(key=lambda x: -x[0])
        # the largest component, refined alone against the drawing, fixes the scale and the view
        fits = []
        for sc, s, R, uv in cand[:6]:
            fit = fit_single(drawing, models[first], R, uv, s)
            if all(abs(np.log(fit[2] / o[2])) > 0.03 or np.linalg.norm(fit[1] - o[1]) > 3 for o in fits):
                fits.append(fit)
        fits.sort(key=lambda x: -x[3])
        out = []
        B_first = box_frame(comps[first].mesh)
        for R1, uv1, s1, _ in fits[:3]:
            # the view implied by the refined first component: R1 = R_view P B^T for the nearest turn P
            M = R1 @ B_first
            P = TURNS[int(np.argmax([np.trace(M @ T.T) for T in TURNS]))]  # noqa: F841 - kept for clarity
            R_view_fix = R1 @ B_first @ P.T
            saved = [c.rotations for c in comps]
            for k, c in enumerate(comps):
                if k != first:
                    c.rotations = self._orientations(c, R_view_fix)
            comps[first].rotations = [R1]
            sols = self._arrange(drawing, prox_w, f, comps, models, order, s1, fixed={first: (R1, uv1)})
            for sol in sols:
                sol["score"], sol["conf"] = self.score(drawing, comps, sol["R"], sol["t"], sol["s"])
                sol["rotations"] = [list(c.rotations) for c in comps]
                out.append(sol)
            for c, r in zip(comps, saved):
                c.rotations = r
        return out

    def _arrange(self, drawing: Drawing, prox_w: np.ndarray, f: float, comps: list[Component],
                 models: list[EdgeModel], order: list[int], s: float,
                 fixed: dict[int, tuple[np.ndarray, np.ndarray]] | None = None, beam: int = 2) -> list[dict]:
        """Beam search at scale s: largest first, each component on the lines the others have not claimed; the
        `beam` best partial arrangements (by matched line length) go on."""
        S = drawing.size
        sw = s * f
        C = len(comps)
        states: list[tuple[float, np.ndarray, list, list]] = [(0.0, prox_w.copy(), [None] * C, [None] * C)]
        for k in order:
            hyp = []
            for R in comps[k].rotations:
                p3 = models[k].points(R, 1.0 / sw)
                if len(p3) >= 3:
                    hyp.append((R, (p3 @ R.T)[:, :2] * sw))
            if not hyp:
                return []
            new = []
            for total, resid, R_out, uv_out in states:
                if fixed and k in fixed:
                    R, uv = fixed[k]
                    options = [(0.0, R, uv * f, hyp[0][1])]
                else:
                    res = Correlator(resid).best([h[1] for h in hyp])
                    options = sorted(((sc, R, uv, p2) for (R, p2), (sc, uv) in zip(hyp, res)),
                                     key=lambda o: -o[0])[:beam]
                for sc, R, uv, p2 in options:
                    # claim the ink this component explains (its inlier points only)
                    q = np.floor(p2 + uv).astype(int)
                    ok = (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < resid.shape[1]) & (q[:, 1] < resid.shape[0])
                    q = q[ok]
                    claim = np.zeros(resid.shape, np.uint8)
                    claim[q[:, 1], q[:, 0]] = 1
                    claim = cv2.dilate(claim, np.ones((3, 3), np.uint8))
                    r2 = resid.copy()
                    r2[claim > 0] = 0
                    Ro, Uo = list(R_out), list(uv_out)
                    Ro[k], Uo[k] = R, uv / f
                    new.append((total + sc, r2, Ro, Uo))
            states = sorted(new, key=lambda x: -x[0])[:beam]
        out = []
        for total, _, R_out, uv_out in states:
            R_arr = np.array(R_out)
            xy = (np.array(uv_out) - S / 2) / s
            t = np.concatenate([xy, np.zeros((C, 1))], axis=1)
            t = self._depths(comps, R_arr, t, s, drawing)
            out.append({"R": R_arr, "t": t, "s": s, "score": total})
        return out

    # -- depth from contacts
    def _depth_maps(self, comp: Component, R: np.ndarray, t: np.ndarray, s: float, S: int
                    ) -> tuple[np.ndarray, np.ndarray]:
        """(front, back) depth of one component alone (inf / -inf where it is absent)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        cam = Camera(T, size=S, scale=s)
        front = rasterize([comp.mesh], cam, cull=False).depth
        F = np.diag([1.0, 1.0, -1.0, 1.0]) @ T  # mirrored along z: the nearest is then the farthest
        back = -rasterize([comp.mesh], Camera(F, size=S, scale=s), cull=False).depth
        return front, back

    def _depths(self, comps: list[Component], R: np.ndarray, t: np.ndarray, s: float, drawing: Drawing,
                size: int = 256) -> np.ndarray:
        """Each component's depth where it touches its neighbour; the tree grows from the largest component."""
        S = drawing.size
        f = size / S
        sf = s * f
        maps = []
        for k, c in enumerate(comps):
            tt = t[k].copy()
            tt[2] = 0.0
            maps.append(self._depth_maps(c, R[k], tt, sf, size))
        C = len(comps)
        sil = [np.isfinite(m[0]) for m in maps]
        ink = cv2.resize(drawing.ink.astype(np.uint8), (size, size), interpolation=cv2.INTER_AREA) > 0
        # the drawing near the overlap, at the working size (dilated: an area resize moves thin lines by a pixel)
        ink = cv2.dilate(ink.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0

        ink_full = cv2.dilate(drawing.ink.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0

        def pair_lines(a: int, b: int, za: float, zb: float, n: int = size) -> np.ndarray:
            """Hidden-line edges of a and b drawn together at the given depths, n x n pixels."""
            ms = []
            for k, z_k in ((a, za), (b, zb)):
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R[k], [t[k][0], t[k][1], z_k]
                ms.append(comps[k].mesh.copy().apply_transform(T))
            return edges_from_buffers(rasterize(ms, Camera(np.eye(4), size=n, scale=s * n / S), part_ids=[0, 1],
                                                cull=False))

        placed = {int(np.argmax([c.area for c in comps]))}
        z = np.zeros(C)
        kern = np.ones((5, 5), np.uint8)
        dil = [cv2.dilate(m.astype(np.uint8), kern) > 0 for m in sil]
        while len(placed) < C:
            best = None
            for a in placed:
                for b in range(C):
                    if b in placed:
                        continue
                    ov = sil[a] & sil[b]
                    n = int(ov.sum())
                    near = int((dil[a] & dil[b]).sum())
                    key = (n > 0, near > 0, comps[a].area, n, near)  # prefer joining the largest placed part
                    if best is None or key > best[0]:
                        best = (key, a, b, ov)
            key, a, b, ov = best
            n, near = key[3], key[4]
            fa, ba = maps[a]
            fb, bb = maps[b]
            if n > 0:
                d_front = float(np.min(fa[ov] - bb[ov]))   # b just in front of a
                d_back = float(np.max(ba[ov] - fb[ov]))    # b just behind a
                ov_d = cv2.dilate(ov.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                # b in front: b's lines show in the overlap; a's do not
                # in front or behind: whichever hidden-line render of the pair the drawing has there
                ov_d = cv2.dilate(ov.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
                fit = []
                for d in (d_front, d_back):
                    e = pair_lines(a, b, z[a], z[a] + d) & ov_d
                    fit.append(float((e & ink).sum()) - float((e & ~ink).sum()))
                if abs(fit[0] - fit[1]) < 0.1 * max(abs(fit[0]), abs(fit[1]), 1.0):
                    # too close to call at the working size (a leg's end under a seat): the drawing's own size
                    big = cv2.resize(ov_d.astype(np.uint8), (S, S), interpolation=cv2.INTER_NEAREST) > 0
                    fit = []
                    for d in (d_front, d_back):
                        e = pair_lines(a, b, z[a], z[a] + d, S) & big
                        fit.append(float((e & ink_full).sum()) - float((e & ~ink_full).sum()))
                dz = d_front if fit[0] >= fit[1] else d_back
                log.debug("depth: front %.4f (fit %.0f) back %.4f (fit %.0f)", d_front, fit[0], d_back, fit[1])
            elif near > 0:
                nb = dil[a] & dil[b]
                ma = 0.5 * (np.where(np.isfinite(fa), fa, np.nan) + np.where(np.isfinite(ba), ba, np.nan))
                mb = 0.5 * (np.where(np.isfinite(fb), fb, np.nan) + np.where(np.isfinite(bb), bb, np.nan))
                ra = cv2.dilate(np.nan_to_num(ma, nan=-1e9).astype(np.float32), kern)
                rb = cv2.dilate(np.nan_to_num(mb, nan=-1e9).astype(np.float32), kern)
                vals = (ra - rb)[nb & (ra > -1e8) & (rb > -1e8)]
                dz = float(np.median(vals)) if len(vals) else 0.0
            else:
                dz = 0.0
            log.debug("depth: %d joins %d (overlap %d px, near %d px): dz %.4f", b, a, n, near, dz)
            z[b] = z[a] + dz
            placed.add(b)
        t = t.copy()
        t[:, 2] = z
        return self._recentre(comps, R, t)

    @staticmethod
    def _recentre(comps: list[Component], R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The frame's origin is the area-weighted surface centroid of the drawn parts (the task's convention), along
        the viewing axis only: the drawing is centred on that centroid, so the image already fixes x and y, and a
        part placed wrong (or hidden) would otherwise drag every other part off its lines."""
        acc, tot = np.zeros(3), 0.0
        for k, c in enumerate(comps):
            tri = c.mesh.triangles
            a = c.mesh.area_faces
            cen = (a[:, None] * tri.mean(axis=1)).sum(0) / max(a.sum(), 1e-12)
            acc += a.sum() * (R[k] @ cen + t[k])
            tot += a.sum()
        out = t.copy()
        out[:, 2] -= acc[2] / max(tot, 1e-12)
        return out

    # -- refinement
    def _render(self, comps: list[Component], R: np.ndarray, t: np.ndarray, s: float, S: int):
        meshes = []
        for k, c in enumerate(comps):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R[k], t[k]
            meshes.append(c.mesh.copy().apply_transform(T))
        buf = rasterize(meshes, Camera(np.eye(4), size=S, scale=s), part_ids=list(range(len(comps))), cull=False)
        return buf, edges_from_buffers(buf)

    def score(self, drawing: Drawing, comps: list[Component], R: np.ndarray, t: np.ndarray, s: float
              ) -> tuple[float, np.ndarray]:
        """Render score (higher is better): F-measure of rendered lines vs ink at 2 px; and per-component
        precision."""
        S = drawing.size
        buf, edge = self._render(comps, R, t, s, S)
        v, u = np.nonzero(edge)
        if len(u) == 0 or drawing.tree is None:
            return 0.0, np.zeros(len(comps))
        pts = np.stack([u + 0.5, v + 0.5], 1)
        d, _ = drawing.tree.query(pts, distance_upper_bound=4.0)
        on = d <= 2.0
        prec = float(on.mean())
        mtree = cKDTree(pts)
        d2, _ = mtree.query(drawing.ink_pts, distance_upper_bound=4.0)
        rec = float((d2 <= 2.0).mean())
        pid = buf.part[v, u]
        per = np.array([float(on[pid == k].mean()) if np.any(pid == k) else 0.0 for k in range(len(comps))])
        f1 = 2 * prec * rec / max(prec + rec, 1e-9)
        return f1, per * rec

    def chamfer(self, drawing: Drawing, comps: list[Component], R: np.ndarray, t: np.ndarray, s: float,
                cap: float = 4.0) -> float:
        """Mean two-way distance (px, each capped at `cap`) between the rendered lines and the ink."""
        _, edge = self._render(comps, R, t, s, drawing.size)
        v, u = np.nonzero(edge)
        if len(u) == 0 or drawing.tree is None:
            return cap
        pts = np.stack([u + 0.5, v + 0.5], 1)
        d1 = np.minimum(drawing.tree.query(pts, distance_upper_bound=cap)[0], cap)
        d2 = np.minimum(cKDTree(pts).query(drawing.ink_pts, distance_upper_bound=cap)[0], cap)
        return 0.5 * (float(d1.mean()) + float(d2.mean()))

    def _refine(self, drawing: Drawing, comps: list[Component], sol: dict) -> dict:
        """Joint Gauss-Newton, twice: the components turned together (their relative rotations, axis turns of
        one view, stay exact) and each turned alone. The free fit must beat the rigid one by FREE_MARGIN: furniture
        parts meet square, and a free fit otherwise spends a few degrees per part on pixel noise."""
        rigid = self._refine_with(drawing, comps, sol, shared=True)
        free = self._refine_with(drawing, comps, sol, shared=False)
        return free if free["score"] > rigid["score"] + FREE_MARGIN else rigid

    def _refine_with(self, drawing: Drawing, comps: list[Component], sol: dict, shared: bool,
                     gates: Sequence[float] | None = None) -> dict:
        S = drawing.size
        R, t, s = sol["R"].copy(), sol["t"].copy(), float(sol["s"])
        f1, conf = self.score(drawing, comps, R, t, s)
        best = {"R": R.copy(), "t": t.copy(), "s": s, "f1": f1, "conf": conf,
                "cost": self.chamfer(drawing, comps, R, t, s)}
        C = len(comps)
        # parameters: rotation vectors (one shared, or one per component), then (x, y) per component, log scale
        n_rot = 3 if shared else 3 * C
        rot_at = [0 if shared else 3 * k for k in range(C)]
        xy_at = [n_rot + 2 * k for k in range(C)]
        n_par = n_rot + 2 * C + 1
        for gate in (REFINE_GATES[: self.refine_iters] if gates is None else gates):
            buf, edge = self._render(comps, R, t, s, S)
            v, u = np.nonzero(edge)
            if len(u) < 6:
                break
            pid = buf.part[v, u]
            depth = buf.depth[v, u]
            uv = np.stack([u + 0.5, v + 0.5], 1)
            P_cam = np.concatenate([(uv - S / 2) / s, depth[:, None]], 1)
            # oriented correspondences: a foot's short edges pair with the foot's ink, not with the long sides'
            uvo = np.hstack([uv, ORIENT_PX * line_orientation(edge)[v, u]])
            # model point -> ink
            d, j = drawing.otree.query(uvo, distance_upper_bound=gate + ORIENT_PX)
            m1 = np.isfinite(d) & (np.linalg.norm(drawing.ink_pts[np.minimum(j, len(drawing.ink_pts) - 1)] - uv,
                                                  axis=1) <= gate)
            # ink -> model point
            mtree = cKDTree(uvo)
            d2, j2 = mtree.query(np.hstack([drawing.ink_pts, ORIENT_PX * drawing.orient]),
                                 distance_upper_bound=gate + ORIENT_PX)
            m2 = np.isfinite(d2) & (np.linalg.norm(uv[np.minimum(j2, len(uv) - 1)] - drawing.ink_pts, axis=1) <= gate)
            src = np.concatenate([np.flatnonzero(m1), j2[m2]])
            dst = np.concatenate([drawing.ink_pts[j[m1]], drawing.ink_pts[m2]])
            if len(src) < 6:
                break
            comp = pid[src]
            X = np.empty((len(src), 3))
            for k in range(C):  # canonical-frame coordinates of each matched model point
                sel = comp == k
                X[sel] = (P_cam[src[sel]] - t[k]) @ R[k]
            x0 = np.zeros(n_par)
            rows = [np.flatnonzero(comp == k) for k in range(C)]

            def turned(x, k):
                return X[rows[k]] @ (Rotation.from_rotvec(x[rot_at[k]: rot_at[k] + 3]).as_matrix() @ R[k]).T

            def resid(x):
                out = np.empty((len(src), 2))
                sc = s * np.exp(x[-1])
                for k in range(C):
                    q = turned(x, k)
                    out[rows[k]] = (q[:, :2] + t[k][:2] + x[xy_at[k]: xy_at[k] + 2]) * sc + S / 2 - dst[rows[k]]
                return out.ravel()

            def jac(x):
                # d pixel / d (rotation vector, x, y, log scale); the rotation's derivative at its current value
                # is taken as at zero (small steps), which is what Gauss-Newton needs near convergence
                J = np.zeros((len(src), 2, n_par))
                sc = s * np.exp(x[-1])
                for k in range(C):
                    q = turned(x, k)
                    r, a, b = rows[k], rot_at[k], xy_at[k]
                    # d(w x q)/dw = -[q]x ; image rows x and y
                    J[r, 0, a + 1], J[r, 0, a + 2] = sc * q[:, 2], -sc * q[:, 1]
                    J[r, 1, a + 0], J[r, 1, a + 2] = -sc * q[:, 2], sc * q[:, 0]
                    J[r, 0, b] = sc
                    J[r, 1, b + 1] = sc
                    J[r, 0, -1] = (q[:, 0] + t[k][0] + x[b]) * sc
                    J[r, 1, -1] = (q[:, 1] + t[k][1] + x[b + 1]) * sc
                return J.reshape(2 * len(src), -1)

            x = gauss_newton_huber(resid, jac, x0)
            Rn = np.array([Rotation.from_rotvec(x[rot_at[k]: rot_at[k] + 3]).as_matrix() @ R[k] for k in range(C)])
            tn = t.copy()
            for k in range(C):
                tn[k, :2] += x[xy_at[k]: xy_at[k] + 2]
            sn = s * float(np.exp(x[-1]))
            tn = self._depths(comps, Rn, tn, sn, drawing)
            # accepted on the truncated chamfer: the F-measure at 2 px saturates a few millimetres from the truth
            cost = self.chamfer(drawing, comps, Rn, tn, sn)
            if cost >= best["cost"] - 1e-4:
                break
            R, t, s = Rn, tn, sn
            f1n, confn = self.score(drawing, comps, R, t, s)
            best = {"R": R.copy(), "t": t.copy(), "s": s, "f1": f1n, "conf": confn, "cost": cost}
        return {"R": best["R"], "t": best["t"], "s": best["s"], "score": best["f1"], "conf": best["conf"],
                "cost": best["cost"]}

    # -- parts the drawing hides: completed by symmetry
    def _complete(self, drawing: Drawing, comps: list[Component], sol: dict, threshold: float = 0.9,
                  max_pen: float = 0.002) -> dict:
        """A component that the drawing does not support, sits inside another, touches none or only doubles
        another's lines, is placed where a copy of it already stands, turned by a symmetry of the base's largest part
        (a stool's fourth leg, hidden behind the seat, goes to the seat's fourth corner). Candidates that pass
        through another component, or double another's lines, are refused; the best-scoring one wins. Such a part's
        confidence is the arrangement's F-measure: the drawing does not show it, it only does not contradict it.

        Doubling: with a square seat turned a quarter (the drawing cannot tell which of the visible legs are the
        base's), the hidden leg's copy settles beside a base leg, on that leg's lines, and scores as well as at the
        free corner; there is no interpenetration to refuse it."""
        from m2s_ros.core.assembly.symmetry import mesh_symmetries
        from m2s_ros.core.planning.collision import convex_from_points

        C = len(comps)
        if C < 2:
            return sol
        R, t, s = sol["R"].copy(), sol["t"].copy(), float(sol["s"])
        hulls = [[convex_from_points(np.asarray(p.vertices, float)) for p in c.parts] for c in comps]
        T = [_pose(R[k], t[k]) for k in range(C)]

        def pen(k: int, Tk: np.ndarray) -> float:
            """Deepest interpenetration with another component, or, for one that touches none, its gap."""
            return abs(min(_gap(hulls[k], Tk, hulls[j], T[j]) for j in range(C) if j != k))

        base = int(np.argmax([c.area for c in comps]))
        largest = max(comps[base].parts, key=lambda m: m.area)
        syms = [_pose(R[base], t[base]) @ S @ invert(_pose(R[base], t[base])) for S in mesh_symmetries([largest])]
        score, conf = float(sol["score"]), np.asarray(sol["conf"], float).copy()
        completed = dict(sol.get("completed", {}))
        f_now: float | None = None
        for k in np.argsort(conf):
            if k == base or len(comps[k].parts) != 1:
                continue
            inside = pen(k, T[k]) > max_pen
            if not inside and f_now is None:  # the arrangement's F-measure, once until a completion changes it
                f_now = self.score(drawing, comps, R, t, s)[0]
            doubled = not inside and self._doubles(drawing, comps, R, t, s, k, f_now)
            if conf[k] >= threshold and not inside and not doubled:
                continue
            mk = comps[k].parts[0]
            # where copies of this part stand now, as poses of k's canonical frame in the camera
            sources = [T[j] @ _aligning(mk, p) for j in range(C) if j != k for p in comps[j].parts
                       if _same_shape(mk, p)]
            taken = [Q[:3, 3] for Q in sources]
            best = None
            shown = []  # candidates that double lines in their turn: (F1, distance to the nearest copy, ...)
            for Q in sources:
                for W in syms:
                    Tk = W @ Q
                    apart = min(np.linalg.norm(Tk[:3, 3] - c) for c in taken)
                    if apart < 0.5 * float(_shape_key(mk)[0]):
                        continue  # onto a copy that is already there
                    if pen(k, Tk) > max_pen:
                        continue
                    R2, t2 = R.copy(), t.copy()
                    R2[k], t2[k] = Tk[:3, :3], Tk[:3, 3]
                    f1, c2 = self.score(drawing, comps, R2, t2, s)
                    if doubled and self._doubles(drawing, comps, R2, t2, s, k, f1):
                        shown.append((f1, apart, R2, t2, c2))
                        continue
                    if best is None or f1 > best[0]:
                        best = (f1, R2, t2, c2)
            if best is None and shown:
                # every copy adds nothing either: a slot the drawing all but hides shows a sliver that is on the
                # ink anyway (the stool's layout 110, step 2: the free corner at F1 1.000 was refused, and the leg
                # stayed 62 mm behind a base leg, on its lines). Of the best, the one farthest from the copies:
                # a slot, not a place beside a part
                top = max(c[0] for c in shown)
                f1, _apart, R2, t2, c2 = max((c for c in shown if c[0] >= top - TIE_F1), key=lambda c: c[1])
                best = (f1, R2, t2, c2)
            log.debug("component %d: conf %.3f inside %s doubled %s; best copy F1 %s (now %.3f)", k, conf[k], inside,
                      doubled, None if best is None else round(best[0], 3), score)
            if best is None or (not inside and best[0] <= score
                                and not (doubled and best[0] >= score - DOUBLED_LOSS)):
                continue
            score, R, t, conf = best[0], best[1], best[2], best[3].copy()
            conf[k] = score
            T[k] = _pose(R[k], t[k])
            f_now = None
            completed[int(k)] = score
            log.debug("component %d completed by symmetry (F1 %.3f)", k, score)
        if completed == sol.get("completed", {}):
            return sol
        return {**sol, "R": R, "t": t, "score": score, "conf": conf, "completed": completed}

    @staticmethod
    def _completed_conf(sol: dict, conf: np.ndarray) -> np.ndarray:
        """A re-scored arrangement's confidences, with each part completed by symmetry kept at its completion's
        F-measure (the drawing shows none of it: its own precision is 0 and would restart the search)."""
        conf = np.asarray(conf, float).copy()
        for k, v in sol.get("completed", {}).items():
            conf[k] = max(conf[k], v)
        return conf

    def _doubles(self, drawing: Drawing, comps: list[Component], R: np.ndarray, t: np.ndarray, s: float,
                 k: int, f_all: float | None = None) -> bool:
        """Does component k show in the render yet add nothing to its F-measure (its lines drawn by another
        already)? A hidden part shows nothing and is not doubling: the drawing hides it. `f_all`: the
        arrangement's F-measure, where the caller has it."""
        buf, edge = self._render(comps, R, t, s, drawing.size)
        if not np.any(edge & (buf.part == k)):
            return False
        keep = [j for j in range(len(comps)) if j != k]
        if f_all is None:
            f_all = self.score(drawing, comps, R, t, s)[0]
        f_without, _ = self.score(drawing, [comps[j] for j in keep], R[keep], t[keep], s)
        return f_all - f_without < DOUBLED_GAIN

    def _symmetrize(self, drawing: Drawing, comps: list[Component], sol: dict, near: float = 0.015,
                    max_cost: float = 0.1) -> dict:
        """Copies of one part that a symmetry of the base's largest part maps onto each other are made to agree.

        A leg's position along its length shows only at its foot; the same error is across the next leg's length,
        where the drawing sees it well. A component within `near` (m) of a symmetric image of a copy inside the base
        goes exactly there (the base is one rigid piece); copies placed alone are averaged through the symmetry.
        Kept only if the truncated chamfer grows by less than `max_cost` px."""
        from m2s_ros.core.assembly.symmetry import mesh_symmetries

        C = len(comps)
        if C < 2:
            return sol
        R, t, s = sol["R"].copy(), sol["t"].copy(), float(sol["s"])
        base = int(np.argmax([c.area for c in comps]))
        Tb = _pose(R[base], t[base])
        largest = max(comps[base].parts, key=lambda m: m.area)
        W = [Tb @ S @ invert(Tb) for S in mesh_symmetries([largest])]
        singles = [k for k in range(C) if k != base and len(comps[k].parts) == 1]

        def centre(k: int) -> np.ndarray:
            return R[k] @ _box_centre(comps[k].parts[0]) + t[k]

        def images(c: np.ndarray) -> list[np.ndarray]:
            return [Wi[:3, :3] @ c + Wi[:3, 3] for Wi in W]

        # the base's other parts and where they stand in the camera frame
        fixed = [(p, Tb[:3, :3] @ _box_centre(p) + Tb[:3, 3]) for p in comps[base].parts if p is not largest]
        new_c: dict[int, np.ndarray] = {}
        for k in singles:
            mk = comps[k].parts[0]
            ck = centre(k)
            exact = [q for p, q0 in fixed if _same_shape(mk, p) for q in images(q0)]
            d = [np.linalg.norm(q - ck) for q in exact]
            if d and min(d) < near:
                new_c[k] = exact[int(np.argmin(d))]
                continue
        # copies placed alone: each may slide only along its blind direction (a stick's length in the image, with
        # its contact kept), by the amounts that best make the symmetric images agree (least squares)
        free = [k for k in singles if k not in new_c]
        blind = {k: self._blind_direction(comps[k], R[k]) for k in free}
        free = [k for k in free if blind[k] is not None]
        ties = []
        for a, k in enumerate(free):
            for j in free[a + 1:]:
                if not _same_shape(comps[k].parts[0], comps[j].parts[0]):
                    continue
                ck, cj = centre(k), centre(j)
                d = [np.linalg.norm(q - cj) for q in images(ck)]
                i = int(np.argmin(d))
                if d[i] < near:
                    ties.append((k, j, W[i]))
        if ties:
            col = {k: n for n, k in enumerate(free)}
            A = np.zeros((3 * len(ties), len(free)))
            b = np.zeros(3 * len(ties))
            for r, (k, j, Wi) in enumerate(ties):
                A[3 * r: 3 * r + 3, col[j]] = blind[j]
                A[3 * r: 3 * r + 3, col[k]] = -Wi[:3, :3] @ blind[k]
                b[3 * r: 3 * r + 3] = centre(j) - (Wi[:3, :3] @ centre(k) + Wi[:3, 3])
            lam = np.linalg.solve(A.T @ A + 1e-9 * np.eye(len(free)), -A.T @ b)
            for k in free:
                if any(k in (a, c) for a, c, _ in ties):
                    new_c[k] = centre(k) + lam[col[k]] * blind[k]
        if not new_c:
            return sol
        t2 = t.copy()
        for k, c in new_c.items():
            t2[k] += c - centre(k)
        before = self.chamfer(drawing, comps, R, t, s)
        after = self.chamfer(drawing, comps, R, t2, s)
        if after > before + max_cost:
            log.debug("symmetrizing %s refused: chamfer %.3f -> %.3f px", sorted(new_c), before, after)
            return sol
        log.debug("symmetrized %s: chamfer %.3f -> %.3f px", sorted(new_c), before, after)
        f1, conf = self.score(drawing, comps, R, t2, s)
        return {**sol, "t": t2, "score": f1, "conf": self._completed_conf(sol, conf)}

    @staticmethod
    def _blind_direction(comp: Component, R: np.ndarray, elongation: float = 3.0) -> np.ndarray | None:
        """The camera-frame direction a stick can slide without the drawing seeing more than its free end: along
        its length in the image, with the viewing-axis part that keeps a face-on contact across its end.
        None for a part that is not a stick, or one seen end-on or side-on."""
        B = box_frame(comp.mesh)
        ext = np.ptp(np.asarray(comp.mesh.vertices, float) @ B, axis=0)
        order = np.argsort(ext)[::-1]
        if ext[order[0]] < elongation * ext[order[1]]:
            return None
        a = R @ B[:, order[0]]                     # the stick's axis in the camera frame
        axy = float(np.linalg.norm(a[:2]))
        if axy < 0.2 or abs(a[2]) < 0.2:
            return None
        d = np.r_[a[:2] / axy, -axy / a[2]]       # in the image along the axis, and across the axis in 3-D
        return d / np.linalg.norm(d)

    def _refine_fine(self, image: np.ndarray, drawing: Drawing, comps: list[Component], sol: dict) -> dict:
        """A last rigid refinement on the drawing at up to `fine_size` px: at the working size a pixel is ~3 mm
        and a part's depth follows its image position through the contacts, so parts end 10-20 mm off with a
        perfect render. Kept only if the fine chamfer drops; the working-size confidences stay."""
        if self.fine_size <= drawing.size or max(np.shape(image)[:2]) <= drawing.size:
            return sol
        fine = Drawing.from_image(image, self.fine_size)
        k = fine.size / drawing.size
        start = {"R": sol["R"], "t": sol["t"], "s": float(sol["s"]) * k}
        before = self.chamfer(fine, comps, start["R"], start["t"], start["s"])
        start = self._slide_sticks(fine, comps, start)
        cand = self._refine_with(fine, comps, start, shared=True, gates=FINE_GATES)
        cand = self._swap_alike(fine, comps, cand, shared=True, gates=FINE_GATES)
        log.debug("fine refinement at %d px: chamfer %.3f -> %.3f", fine.size, before, cand["cost"])
        if cand["cost"] >= before - 1e-3:
            return sol
        R, t = cand["R"].copy(), cand["t"].copy()
        if sol.get("completed"):
            # a completed part the drawing hides has no lines to follow: it keeps its place on the base, wherever
            # the base went (one that shows was refined on its lines like the others)
            base = int(np.argmax([c.area for c in comps]))
            move = _pose(R[base], t[base]) @ invert(_pose(sol["R"][base], sol["t"][base]))
            buf, edge = self._render(comps, R, t, cand["s"] / k, drawing.size)
            for j in sol["completed"]:
                if np.any(edge & (buf.part == j)):
                    continue
                Tj = move @ _pose(sol["R"][j], sol["t"][j])
                if any(np.linalg.norm(t[i] - Tj[:3, 3]) < 0.02 for i in range(len(comps)) if i != j):
                    continue  # swapped with a twin by the fine stage: the twin holds that place now
                R[j], t[j] = Tj[:3, :3], Tj[:3, 3]
        return {**sol, "R": R, "t": t, "s": cand["s"] / k}

    def _thickness_moves(self, drawing: Drawing, comps: list[Component], sol: dict, thin: float = 0.25) -> dict:
        """Each board moved by its thickness across its faces, both ways, and refined: its two parallel faces draw
        two lines a thickness apart, and a fit can lock each face on the other's line, which a perfect render
        does not show but a contact then carries into every part it joins. Kept when the truncated chamfer
        drops."""
        if "cost" not in sol:
            sol = {**sol, "cost": self.chamfer(drawing, comps, sol["R"], sol["t"], sol["s"])}
        for k, c in enumerate(comps):
            B = box_frame(c.mesh)
            ext = np.ptp(np.asarray(c.mesh.vertices, float) @ B, axis=0)
            a = int(np.argmin(ext))
            if ext[a] >= thin * np.sort(ext)[1]:
                continue
            best = sol
            for sign in (-1.0, 1.0):
                t = sol["t"].copy()
                t[k] += sign * ext[a] * (sol["R"][k] @ B[:, a])
                t = self._depths(comps, sol["R"], t, sol["s"], drawing)
                # rigid only: the move is a jump between two minima, the parts' relative turns are right (half
                # the time of the free fit too, measured on the box's five boards)
                cand = self._refine_with(drawing, comps, {"R": sol["R"], "t": t, "s": sol["s"]}, shared=True)
                log.debug("component %d moved %+.0f thickness: chamfer %.3f -> %.3f", k, sign, sol["cost"],
                          cand["cost"])
                if cand["cost"] < best["cost"] - 0.01 and cand["score"] >= sol["score"] - 0.005:
                    best = {**sol, **cand}
            sol = best
        return sol

    def _slide_sticks(self, drawing: Drawing, comps: list[Component], sol: dict,
                      steps: Sequence[float] = tuple(np.arange(-0.024, 0.0241, 0.004))) -> dict:
        """Each stick slid along its blind direction (docs: only its free end shows where it is along its length)
        to the offset whose render the drawing explains best (truncated chamfer): a line search that the
        correspondences of the refinement cannot make, the foot's few pixels being outvoted by the long sides."""
        t = sol["t"].copy()
        for k, c in enumerate(comps):
            d = self._blind_direction(c, sol["R"][k])
            if d is None:
                continue
            costs = []
            for a in steps:
                tt = t.copy()
                tt[k] += a * d
                costs.append(self.chamfer(drawing, comps, sol["R"], tt, sol["s"]))
            i = int(np.argmin(costs))
            log.debug("stick %d slid %.0f mm: chamfer %.3f -> %.3f", k, 1000 * steps[i], costs[len(steps) // 2],
                      costs[i])
            t[k] += steps[i] * d
        return {**sol, "t": t}

    def _rescaled(self, drawing: Drawing, comps: list[Component], sol: dict,
                  factors: Sequence[float] = (0.975, 1.025)) -> dict:
        """The refinement again from the scale a little smaller and larger (the parts where they are in metres).
        A board's two parallel faces draw two lines a thickness apart, and a fit a few per cent off in scale locks
        each part one thickness off to match; the truncated chamfer tells the two minima apart."""
        if "cost" not in sol:
            sol = {**sol, "cost": self.chamfer(drawing, comps, sol["R"], sol["t"], sol["s"])}
        best = sol
        for fac in factors:
            cand = self._refine_with(drawing, comps, {"R": sol["R"], "t": sol["t"], "s": float(sol["s"]) * fac},
                                     shared=True)
            log.debug("rescaled x%.3f: chamfer %.3f -> %.3f", fac, best["cost"], cand["cost"])
            if cand["cost"] < best["cost"] - 0.01 and cand["score"] >= best["score"] - 0.005:
                best = {**sol, **cand}
        return best

    def _swap_alike(self, drawing: Drawing, comps: list[Component], sol: dict, rel: float = 0.05,
                    gain: float = 0.01, shared: bool | None = None, gates: Sequence[float] | None = None) -> dict:
        """Parts alike but not identical (a chair's left and right rails, mirror images) are tried in each other's
        places, each laid onto the other's box. The search places each part on the lines that fit it best, and
        mirror twins fit each other's lines nearly as well; at the working size a mirror twin can even score
        better, so the swap is tried again on the drawing at full size. Kept, refined, when the truncated chamfer
        drops."""
        C = len(comps)
        if "cost" not in sol:
            sol = {**sol, "cost": self.chamfer(drawing, comps, sol["R"], sol["t"], sol["s"])}
        pairs = [(a, b) for a in range(C) for b in range(a + 1, C)
                 if comps[a].equiv != comps[b].equiv and _same_shape(comps[a].mesh, comps[b].mesh, rel)]
        for a, b in pairs:
            s = float(sol["s"])
            Ta, Tb = _pose(sol["R"][a], sol["t"][a]), _pose(sol["R"][b], sol["t"][b])
            # a mirror twin lies on the other's box in more than one way nearly as well (the truth was the 2nd
            # and 3rd best on a chair's rails): each part takes, in turn, the one of its best four that the
            # drawing explains best
            R, t = sol["R"].copy(), sol["t"].copy()
            for k, home, other in ((a, Tb, b), (b, Ta, a)):
                N = home @ _aligning(comps[k].mesh, comps[other].mesh)
                R[k], t[k] = N[:3, :3], N[:3, 3]
            for k, home, other in ((a, Tb, b), (b, Ta, a)):
                tries = []
                for M in _alignings(comps[k].mesh, comps[other].mesh, 4):
                    Rk, tk = R.copy(), t.copy()
                    N = home @ M
                    Rk[k], tk[k] = N[:3, :3], N[:3, 3]
                    tk = self._depths(comps, Rk, tk, s, drawing)
                    tries.append((self.chamfer(drawing, comps, Rk, tk, s), Rk, tk))
                _, R, t = min(tries, key=lambda x: x[0])
            cand = self._refine(drawing, comps, {"R": R, "t": t, "s": s}) if shared is None else \
                self._refine_with(drawing, comps, {"R": R, "t": t, "s": s}, shared=shared, gates=gates)
            log.debug("swap %d <-> %d at %d px: F1 %.3f -> %.3f, chamfer %.3f -> %.3f", a, b, drawing.size,
                      sol["score"], cand["score"], sol["cost"], cand["cost"])
            if cand["cost"] < sol["cost"] - gain and cand["score"] >= sol["score"] - 0.005:
                sol = {**sol, **cand}
        return sol

    def _reseat(self, drawing: Drawing, comps: list[Component], sol: dict, threshold: float = 0.85) -> dict:
        """Place again, on the lines the others leave, each component whose rendered lines the drawing lacks."""
        S = drawing.size
        for k in np.argsort(sol["conf"]):
            if sol["conf"][k] >= threshold or len(comps) < 2:
                break
            R, t, s = sol["R"].copy(), sol["t"].copy(), float(sol["s"])
            buf, edge = self._render(comps, R, t, s, S)
            others = edge & (buf.part != k)
            claim = cv2.dilate(others.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            left = drawing.ink & ~claim
            if left.sum() < 10:
                continue
            dt = cv2.distanceTransform((~left).astype(np.uint8), cv2.DIST_L2, 3)
            prox = np.clip(1.0 - (dt - GATE) / GATE, 0.0, 1.0).astype(np.float32)
            f = min(1.0, self.work_size / S)
            prox_w = cv2.resize(prox, (int(round(S * f)),) * 2, interpolation=cv2.INTER_AREA) if f < 1 else prox
            model = EdgeModel(comps[k].mesh)
            hyp = []
            for Rk in comps[k].rotations:
                p3 = model.points(Rk, 1.0 / (s * f))
                if len(p3) >= 3:
                    hyp.append((Rk, (p3 @ Rk.T)[:, :2] * s * f))
            if not hyp:
                continue
            res = Correlator(prox_w).best([h[1] for h in hyp])
            i = int(np.argmax([r[0] for r in res]))
            R[k] = hyp[i][0]
            t[k, :2] = (res[i][1] / f - S / 2) / s
            t = self._depths(comps, R, t, s, drawing)
            f1, conf = self.score(drawing, comps, R, t, s)
            cand = self._refine(drawing, comps, {"R": R, "t": t, "s": s})
            if cand["score"] > sol["score"] + 1e-3:
                sol = cand
        return sol


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _shape_key(mesh: trimesh.Trimesh) -> np.ndarray:
    """Sorted box extents and the area: equal for copies of one part, in any frame."""
    V = np.asarray(mesh.vertices, float)
    ext = np.sort(np.ptp(V @ box_frame(mesh), axis=0))
    return np.r_[ext, np.sqrt(mesh.area)]


def _same_shape(a: trimesh.Trimesh, b: trimesh.Trimesh, rel: float = 0.02) -> bool:
    ka, kb = _shape_key(a), _shape_key(b)
    return bool(np.all(np.abs(ka - kb) <= rel * max(float(ka.max()), 1e-9)))


def _aligning(src: trimesh.Trimesh, dst: trimesh.Trimesh) -> np.ndarray:
    """The rigid transform that lays `src` onto a copy of itself, `dst` (box frames and the best axis turn)."""
    return _alignings(src, dst, 1)[0]


def _alignings(src: trimesh.Trimesh, dst: trimesh.Trimesh, n: int) -> list[np.ndarray]:
    """The n best distinct transforms that lay `src` onto `dst`, best first (a mirror image lies on its twin in
    more than one way nearly as well)."""
    Bs, Bd = box_frame(src), box_frame(dst)
    cs, cd = _box_centre(src), _box_centre(dst)
    V = np.asarray(src.vertices, float)
    tree = cKDTree(np.asarray(dst.vertices, float))
    scored = []
    for P in TURNS:
        R = Bd @ P @ Bs.T
        T = _pose(R, cd - R @ cs)
        scored.append((float(tree.query(transform_points(T, V))[0].max()), T))
    scored.sort(key=lambda x: x[0])
    out: list[np.ndarray] = []
    for _, T in scored:
        if all(np.abs(T[:3, :3] - O[:3, :3]).max() > 1e-6 for O in out):
            out.append(T)
        if len(out) >= n:
            break
    return out


def _box_centre(mesh: trimesh.Trimesh) -> np.ndarray:
    B = box_frame(mesh)
    W = np.asarray(mesh.vertices, float) @ B
    return B @ (0.5 * (W.min(0) + W.max(0)))


def _gap(hulls_a: Sequence, Ta: np.ndarray, hulls_b: Sequence, Tb: np.ndarray) -> float:
    """Signed distance (m) between two bodies made of convex pieces: the gap when apart, minus the deepest
    interpenetration of two pieces when they overlap (coal: GJK, EPA)."""
    import coal

    req, res = coal.DistanceRequest(), coal.DistanceResult()
    gaps = []
    for ha in hulls_a:
        for hb in hulls_b:
            res.clear()
            gaps.append(float(coal.distance(ha, coal.Transform3s(Ta[:3, :3], Ta[:3, 3]), hb,
                                            coal.Transform3s(Tb[:3, :3], Tb[:3, 3]), req, res)))
    return min(gaps)


def make_estimator(method: str, checkpoint: str | None = None) -> "DrawingPoseEstimator | PoseEstimator":
    """ours: network + drawing search; network: the checkpoint alone; search: drawing search, no network."""
    if method == "network":
        est = PoseEstimator.load(checkpoint)
        est.method = "network"  # type: ignore[attr-defined]
        return est
    if method == "ours":
        return DrawingPoseEstimator(network=PoseEstimator.load(checkpoint))
    if method == "search":
        return DrawingPoseEstimator(network=None)
    raise ValueError(f"unknown pose method {method!r}; expected one of {METHODS}")
