"""Grasp candidates by the paper's heuristics, from a part's points in the world.

- Stick-shaped parts (one PCA axis much longer than the other two): at the centroid, top-down, the fingers closing
  across the thin horizontal axis (plus a few offsets along the stick, ranked lower, for when the centroid is
  blocked or out of reach).
- Frames lying flat (boards with openings): top-down across an outer bar, as a stick (`member_grasps`).
- Flat, thin parts (boards): on a thin edge, the fingers closing across the board's thickness, the tool point
  `edge_depth` (about 3 cm) inside the edge face ("below the top surface" for a board standing on its edge), on
  each rim edge whose approach does not come from below.

Tool frame convention (see kinematics.py): z = approach direction, y = closing direction. The planner ranks the
candidates by reachability (IK, distance from the current configuration) and clearance, and adds the approach
(pre-grasp `approach_distance` back along z) and the retreat (lift along world +z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m2s_ros.core.geometry import invert

Z = np.array([0.0, 0.0, 1.0])


@dataclass
class GraspSettings:
    stick_ratio: float = 3.0  # longest extent / middle extent above this: a stick
    board_thickness: float = 0.05  # thinnest extent below this (and not a stick): a board
    edge_depth: float = 0.03  # m, tool point inside the board's edge
    max_width: float = 0.080  # m, widest part the open gripper (~85 mm) takes with margin
    approach_distance: float = 0.10  # m
    lift_distance: float = 0.10  # m
    table_clearance: float = 0.004  # m, tool point (closed fingertips) above the table
    stick_offsets: tuple[float, ...] = (0.0, 0.25, -0.25, 0.45, -0.45)  # fractions of the half length
    board_offsets: tuple[float, ...] = (0.0, 0.35, -0.35)
    short_edge: float = 0.20  # m, a top edge shorter than this is taken above the board's centroid only
    # rad: edge approaches also turned about the edge (from above at an angle: a flat board's edge that overhangs a
    # support). Off by default: in this cell such grasps are out of reach (see the issue notes).
    edge_tilts: tuple[float, ...] = (0.0,)

    @staticmethod
    def from_params(p: dict) -> "GraspSettings":
        d = GraspSettings()
        kw = {k: type(getattr(d, k))(v) if not isinstance(getattr(d, k), tuple) else tuple(float(x) for x in v)
              for k, v in p.items() if hasattr(d, k)}
        return GraspSettings(**kw)


@dataclass
class Grasp:
    T_world_tool: np.ndarray
    width: float  # part extent across the fingers, m
    kind: str  # "stick_top" | "board_edge"
    prior: float  # geometric preference in [0, 1] (1: the heuristic's first choice)

    @property
    def approach(self) -> np.ndarray:
        return self.T_world_tool[:3, 2].copy()

    def pre_grasp(self, distance: float) -> np.ndarray:
        T = self.T_world_tool.copy()
        T[:3, 3] -= distance * self.approach
        return T

    def lifted(self, distance: float) -> np.ndarray:
        T = self.T_world_tool.copy()
        T[:3, 3] += distance * Z
        return T

    def T_tool_mesh(self, T_world_mesh: np.ndarray) -> np.ndarray:
        return invert(self.T_world_tool) @ T_world_mesh


def _frame(z: np.ndarray, y: np.ndarray, p: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    y = y - (y @ z) * z
    y = y / np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = np.cross(y, z), y, z, p
    return T


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """v turned by `angle` about the unit `axis` (Rodrigues)."""
    k = axis / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(k, v) * np.sin(angle) + k * (k @ v) * (1 - np.cos(angle))


def part_shape(points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre of the extents, axes (3, 3) as columns by decreasing extent, extents, centroid) from PCA."""
    pts = np.asarray(points_world, float)
    c = pts.mean(axis=0)
    _, V = np.linalg.eigh(np.cov((pts - c).T))
    V = V[:, ::-1]
    proj = (pts - c) @ V
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    ext = hi - lo
    order = np.argsort(-ext)
    V, lo, hi, ext = V[:, order], lo[order], hi[order], ext[order]
    centre = c + V @ ((lo + hi) / 2)
    return centre, V, ext, c


def box_shape(points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """As `part_shape`, from the minimum-volume oriented bounding box (trimesh) instead of PCA: a board that is not
    a plain rectangle (a chair's side frame) has PCA axes turned against its outline, and a grasp "aligned with
    the bounding box" then misses its edge."""
    import trimesh

    pts = np.asarray(points_world, float)
    to_origin, ext = trimesh.bounds.oriented_bounds(pts)
    T = invert(np.asarray(to_origin, float))
    order = np.argsort(-np.asarray(ext, float))
    V = T[:3, :3][:, order]
    if np.linalg.det(V) < 0:
        V[:, 2] *= -1
    return T[:3, 3].copy(), V, np.asarray(ext, float)[order], pts.mean(axis=0)


def classify(ext: np.ndarray, s: GraspSettings) -> str:
    if ext[0] > s.stick_ratio * ext[1]:
        return "stick"
    if ext[2] < s.board_thickness:
        return "board"
    return "block"


def grasp_candidates(points_world: np.ndarray, s: GraspSettings = GraspSettings(), table_z: float = 0.0,
                     pieces: list[np.ndarray] | None = None) -> list[Grasp]:
    """Candidate grasps, best prior first. Empty when no heuristic fits (e.g. wider than the gripper). `pieces`:
    the part's convex pieces (world vertices) where `points_world` are only their corners; a frame's bars are found
    on their surfaces."""
    centre, V, ext, centroid = part_shape(points_world)
    kind = classify(ext, s)
    if kind == "stick" and ext[2] < s.board_thickness and ext[1] > s.max_width:
        kind = "board"  # a long slat: too wide to close across its face, so it is taken on its edge like a board
    if kind == "board":  # edges of the bounding box, as the paper grasps boards (about 3 cm below the top edge)
        centre, V, ext, centroid = box_shape(points_world)
    out: list[Grasp] = []
    if kind in ("stick", "block"):
        long_axis = V[:, 0]
        horiz = long_axis - (long_axis @ Z) * Z
        standing = np.linalg.norm(horiz) < 0.3  # within about 17 deg of upright
        offsets = s.stick_offsets[:1] if standing else s.stick_offsets  # along its length is up: no offsets
        if standing:  # a stick standing upright: close across its thinner axis
            horiz = V[:, 1] - (V[:, 1] @ Z) * Z
        horiz /= np.linalg.norm(horiz)
        close = np.cross(Z, horiz)
        pts = np.asarray(points_world, float)
        width = float(np.ptp(pts @ close))
        if width <= s.max_width:
            top = float(pts[:, 2].max())
            for k, off in enumerate(offsets):
                p = centroid + off * ext[0] / 2 * horiz
                p[2] = max(centroid[2], table_z + s.table_clearance, top - 0.05)
                for flip in (1.0, -1.0):  # the same grasp turned half a turn about the approach
                    out.append(Grasp(_frame(-Z, flip * close, p), width, "stick_top", 1.0 - 0.15 * k))
    if kind in ("board", "block") or not out:
        thin = V[:, 2]
        width = float(ext[2])
        if width <= s.max_width:
            proj = (np.asarray(points_world, float) - centre) @ V
            lo, hi = proj.min(axis=0), proj.max(axis=0)
            # a board standing on an edge (in a rack) is taken on its top edge only, as the paper does: an end
            # edge grasp holds it sideways, and a sideways tool cannot set it down on its edge at the target
            upright = kind == "board" and any(abs(V[:, ai] @ Z) > 0.7 for ai in (0, 1))
            for ai, other in ((0, 1), (1, 0)):
                for sign in (1.0, -1.0):
                    d = sign * V[:, ai]  # outward normal of the edge face
                    approach = -d
                    if approach @ Z > 0.3:  # would come from below the part
                        continue
                    if upright and approach @ Z > -0.7:
                        continue
                    edge = hi[ai] if sign > 0 else -lo[ai]
                    along = V[:, other]  # the edge's direction
                    for tilt in s.edge_tilts:
                        for tsign in ((1.0, -1.0) if tilt else (1.0,)):
                            # Turn approach and closing axis about the edge: a flat board's edge can then be taken
                            # from above at an angle (the lower finger under an overhang, the wrist higher).
                            a = _rotate(approach, along, tsign * tilt)
                            if a @ Z > 0.3:  # would come from below
                                continue
                            y = _rotate(thin, along, tsign * tilt)
                            # a short top edge (a board standing on its end, the backrest) is taken above its
                            # centroid only: held off it, the board swung 7 deg in the fingers
                            short = ext[other] < s.short_edge
                            offsets = (0.0,) if short else s.board_offsets
                            mid = float((centroid - centre) @ along) if short else 0.0
                            for k, off in enumerate(offsets):
                                p = centre + d * (edge - s.edge_depth) + along * (off * ext[other] / 2 + mid)
                                prior = 0.8 - 0.1 * k + 0.15 * float(-a @ Z) - 0.1 * (tilt > 0)
                                for flip in (1.0, -1.0):
                                    out.append(Grasp(_frame(a, flip * y, p), width / max(np.cos(tilt), 0.5),
                                                     "board_edge", prior))
    if kind == "board":
        out += member_grasps(points_world if pieces is None else piece_surface(pieces), s, table_z)
    out.sort(key=lambda g: -g.prior)
    return out


def piece_surface(pieces: list[np.ndarray], n: int = 3000, seed: int = 0) -> np.ndarray:
    """Points on the surfaces of convex pieces given by their vertices (a planning-scene body's meshes)."""
    import trimesh

    from m2s_ros.core.mesh import sample_surface

    hulls = [trimesh.convex.convex_hull(np.asarray(v, float)) for v in pieces if len(v) >= 4]
    return sample_surface(hulls, n, seed=seed)[0]


def member_grasps(points_world: np.ndarray, s: GraspSettings = GraspSettings(), table_z: float = 0.0,
                  window: float = 0.015, bin_size: float = 0.004, finger_gap: float = 0.025) -> list[Grasp]:
    """Top-down grasps across an outer member of a frame lying flat (SUNDVIK's side frame: an open board): the
    stick heuristic on the bar along a long edge, where the bar is narrower than the open gripper and an opening
    inside it leaves room for the inner finger. A solid board lying flat has none. Ranked above the edge grasps of
    a board lying flat, whose lower finger would be under it."""
    centre, V, ext, centroid = box_shape(points_world)
    if abs(float(V[:, 2] @ Z)) < 0.9:  # not lying flat
        return []
    pts = np.asarray(points_world, float)
    proj = (pts - centre) @ V
    lo, hi = proj.min(axis=0), proj.max(axis=0)
    top = float(pts[:, 2].max())
    n_bins = int(np.ceil(ext[1] / bin_size)) + 1
    out: list[Grasp] = []
    for sign in (1.0, -1.0):  # the two long edges
        edge = hi[1] if sign > 0 else lo[1]
        for f in np.linspace(-0.8, 0.8, 9):  # along the edge
            a = (lo[0] + hi[0]) / 2 + f * ext[0] / 2
            near = proj[np.abs(proj[:, 0] - a) < window]
            if len(near) < 10:
                continue
            solid = np.zeros(n_bins, bool)
            solid[np.clip((sign * (edge - near[:, 1]) / bin_size).astype(int), 0, n_bins - 1)] = True
            if not solid[0] or solid.all():
                continue
            w = int(np.argmin(solid))  # the bar: solid from the edge up to the first empty bin
            rest = solid[w:]
            gap = int(np.argmax(rest)) if rest.any() else len(rest)
            width = w * bin_size
            if width + 0.01 > s.max_width or gap * bin_size < finger_gap:
                continue
            p = centre + V[:, 0] * a + V[:, 1] * (edge - sign * width / 2)
            p[2] = max(float(centroid[2]), table_z + s.table_clearance, top - 0.05)
            for flip in (1.0, -1.0):
                out.append(Grasp(_frame(-Z, flip * V[:, 1], p), width, "member_top", 0.9 - 0.1 * abs(f)))
    return out


def loosening_shift(shift: np.ndarray, T_world_tool: np.ndarray, kind: str) -> float:
    """How far a held part moved in the hand (world vector, m) in the directions that loosen the hold: all of it,
    except along the gripped edge of a board (`board_edge`: closing across the board, the edge along the tool's x
    axis), where a board stays held as firmly 10-30 mm off-centre and the place is planned from where it is seen."""
    d = np.asarray(shift, float)
    if kind == "board_edge":
        e = np.asarray(T_world_tool, float)[:3, 0]
        d = d - e * float(d @ e)
    return float(np.linalg.norm(d))
