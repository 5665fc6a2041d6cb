"""Random initial layouts of an item's parts on the table: stable resting poses, no overlaps, reachable by both arms.

The base part goes near the table centre in the assembled item's stable pose that rests on it, so the other parts
assemble above it; its assembled footprint is kept clear of the loose parts.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping

import numpy as np
import trimesh

from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import transform_points
from m2s_ros.core.mesh import load_mesh, sample_surface

log = logging.getLogger(__name__)

MeshLike = trimesh.Trimesh | str | Path

LAYOUT_VERSION = 2  # bump when a change of this module moves where parts are laid out (cached layouts are redrawn)


def _as_mesh(m: MeshLike) -> trimesh.Trimesh:
    return m if isinstance(m, trimesh.Trimesh) else load_mesh(m)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _stable_poses(mesh: trimesh.Trimesh, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(transforms (k,4,4), probabilities (k,)): resting poses on z = 0, most probable first."""
    try:
        T, prob = mesh.convex_hull.compute_stable_poses(n_samples=1, threshold=0.0)
        if len(T):
            order = np.argsort(-np.asarray(prob))[:n]
            return np.asarray(T)[order], np.asarray(prob)[order] / np.sum(np.asarray(prob)[order])
    except Exception as e:  # noqa: BLE001 - degenerate (flat) meshes: fall back to lying as stored
        log.debug("stable poses failed: %s", e)
    T = np.eye(4)
    T[2, 3] = -mesh.bounds[0, 2]
    return T[None], np.ones(1)


def _stands_on_end(mesh: trimesh.Trimesh, T: np.ndarray, ratio: float = 3.0) -> bool:
    """A stick (longest extent over `ratio` times the middle one) whose long axis `T` turns upright: parts are laid
    out lying, as the top-down stick grasp needs (a leg on its end is a rarely drawn stable pose, and no arm took it)."""
    ext = np.sort(np.ptp(np.asarray(mesh.vertices), axis=0))
    if ext[2] < ratio * ext[1]:
        return False
    pts = transform_points(T, np.asarray(mesh.vertices))
    return bool(np.ptp(pts[:, 2]) > 0.7 * ext[2])


def reachable_region(cell: CellConfig, margin: float = 0.05, reach: float = 0.68, min_dist: float = 0.2
                     ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(lo_xy, hi_xy, reach, min_dist): the loose-parts area (config `cell.layout.loose_area`, else the table less
    a margin) and the radial band around every arm base that both arms reach with a top-down grasp (measured with
    PyBullet IK: 0.70 m from the base axis at table height; a margin is kept for wrist orientation)."""
    if cell.loose_area is not None:
        return np.asarray(cell.loose_area[:2], float), np.asarray(cell.loose_area[2:], float), reach, min_dist
    half = np.asarray(cell.table_size[:2], float) / 2 - margin
    return -half, half, reach, min_dist


def is_board(mesh: trimesh.Trimesh) -> bool:
    """Flat and thin (thinnest extent under the grasp heuristics' board thickness) and wider than the open gripper
    across its face: lying flat it cannot be taken from above, nor along its edge (the edge is at the table), so
    it is presented standing in a rack. A slat narrow enough to take from above lies on the table."""
    from m2s_ros.core.planning.grasps import GraspSettings, box_shape

    s = GraspSettings()
    _, _, ext, _ = box_shape(np.asarray(mesh.vertices, float))
    return bool(ext[2] < s.board_thickness and ext[1] > s.max_width)


def upright_rotations(mesh: trimesh.Trimesh, band: float = 0.04, seed: int = 0) -> list[np.ndarray]:
    """Rotations (4x4, no translation) standing a board on its long edge: longest axis along x, thinnest along
    y, middle axis up; the four sign choices, those with the most material along the top edge (where the gripper
    takes it) first."""
    from m2s_ros.core.planning.grasps import box_shape

    _, V, _, _ = box_shape(np.asarray(mesh.vertices, float))
    E = np.column_stack([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0]])  # world axis for each PCA axis
    pts = sample_surface(mesh, 600, seed=seed)[0]
    out = []
    for sx, sz in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        W = V * np.array([sx, sz, 1.0])
        R = E @ W.T
        if np.linalg.det(R) < 0:  # the thin axis' sign is free: keep a proper rotation
            W[:, 2] *= -1
            R = E @ W.T
        z = pts @ R[2]
        top_share = float(np.mean(z > z.max() - band))
        T = np.eye(4)
        T[:3, :3] = R
        out.append((-round(top_share, 2), len(out), T))
    out.sort(key=lambda t: t[:2])
    return [T for _, _, T in out]


def rack_slots(cell: CellConfig) -> list[tuple[str, int, np.ndarray, float]]:
    """(rack, slot index, T_world_slot, slot width) of every slot: the slot frame sits on the plate's top surface
    at the slot's centre line, x along it, z up."""
    out = []
    for r in cell.racks:
        T = r.T_world_rack()
        for k, (y, w) in enumerate(zip(r.slot_offsets(), r.slot_widths)):
            S = np.eye(4)
            S[:3, 3] = (0.0, y, r.plate)
            out.append((r.name, k, T @ S, w))
    return out


def board_in_rack(mesh: trimesh.Trimesh, T_world_slot: np.ndarray, R: np.ndarray, lift: float = 0.0005,
                  stop_x: float | None = None) -> np.ndarray:
    """T_world_mesh of a board standing in a slot: rotated by R, centred across the slot, just above its floor;
    along the slot centred, or with its end `lift` from the end stop at slot-frame x `stop_x`."""
    T = R.copy()
    pts = transform_points(T, np.asarray(mesh.vertices, float))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    c = (lo + hi) / 2
    T[:3, 3] -= [c[0], c[1], lo[2] - lift]
    if stop_x is not None:
        T[0, 3] += stop_x - np.sign(stop_x) * ((hi[0] - lo[0]) / 2 + lift)
    return T_world_slot @ T


def place_boards(ms: Mapping[str, trimesh.Trimesh], cell: CellConfig, rng: np.random.Generator,
                 targets: Mapping[str, np.ndarray] | None = None, clearance: float = 0.004, max_height: float = 0.40
                 ) -> dict[str, np.ndarray]:
    """T_world_mesh of each board that fits a free rack slot (thickness + clearance within the slot's width,
    length within the rack's plus 5 cm each side); thick boards first, into the narrowest slot that takes them,
    in the rack nearest the board's place in the assembled item (`targets`: xy per board) when it has one free:
    the arm that reaches that rack then reaches the board's slot too, with no hand-over."""
    from m2s_ros.core.planning.grasps import box_shape

    racks = {r.name: r for r in cell.racks}
    free = rack_slots(cell)
    out: dict[str, np.ndarray] = {}
    shapes = {pid: box_shape(np.asarray(m.vertices, float))[2] for pid, m in ms.items()}
    def sided(k: str) -> bool:  # its place is off the centre line: one rack is better for it
        g = None if targets is None else targets.get(k)
        return g is not None and abs(float(g[0])) > 0.05

    # boards that need a given rack first, then thick before thin (the wide slots are few)
    for pid in sorted(ms, key=lambda k: (not sided(k), -shapes[k][2], k)):
        ext = shapes[pid]
        fits = [s for s in free if ext[2] + clearance <= s[3] and ext[1] <= max_height
                and ext[0] <= racks[s[0]].length + 0.10]
        if not fits:
            log.warning("no rack slot takes board %s (%.3f x %.3f x %.3f m); it lies on the table", pid, *ext)
            continue
        goal = None if targets is None else targets.get(pid)
        if sided(pid):  # off the centre line: one arm's side
            near = min(racks, key=lambda n: abs(racks[n].centre[0] - float(goal[0])))
            if any(s[0] == near for s in fits):
                fits = [s for s in fits if s[0] == near]
        narrowest = min(s[3] for s in fits)
        fits = [s for s in fits if s[3] <= narrowest + 1e-9]
        # the camera looks from the front: a tall board in a front slot would hide a low one behind it, so tall
        # boards take the back-most free slot and low ones the front-most
        tall = ext[1] > 0.15
        slot = max(fits, key=lambda s: (s[1] if tall else -s[1], float(rng.random())))
        free.remove(slot)
        out[pid] = board_in_rack(ms[pid], slot[2], upright_rotations(ms[pid])[0], stop_x=racks[slot[0]].stop_x())
    return out


def _reachable(xy: np.ndarray, cell: CellConfig, reach: float, min_dist: float, both: bool = True) -> bool:
    ok = [min_dist <= float(np.linalg.norm(xy - arm.base[:2, 3])) <= reach for arm in cell.arms.values()]
    return all(ok) if both else any(ok)


def _footprint(points: np.ndarray, margin: float) -> np.ndarray:
    """Axis-aligned xy box (xmin, ymin, xmax, ymax) of points, grown by a margin."""
    lo, hi = points[:, :2].min(axis=0) - margin, points[:, :2].max(axis=0) + margin
    return np.concatenate([lo, hi])


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])


def base_resting_pose(meshes: Mapping[str, trimesh.Trimesh], base_part: str) -> np.ndarray:
    """T (mesh frame -> table) of the assembled item's most probable stable pose in which the base part touches the
    table (it carries the item); the item's xy centre lands at the origin."""
    item = trimesh.util.concatenate(list(meshes.values()))
    T_all, prob = _stable_poses(item, n=16)
    base_pts = np.asarray(meshes[base_part].vertices)
    item_pts = np.asarray(item.vertices)
    other_pts = np.concatenate([np.asarray(m.vertices) for k, m in meshes.items() if k != base_part] or
                               [np.empty((0, 3))])
    chosen = None
    # best: the base part alone touches the table (it carries the item); else: it touches it among others
    for only_base in (True, False):
        for T in T_all:
            zmin_item = transform_points(T, item_pts)[:, 2].min()
            base_down = transform_points(T, base_pts)[:, 2].min() <= zmin_item + 2e-3
            others_up = len(other_pts) == 0 or transform_points(T, other_pts)[:, 2].min() > zmin_item + 2e-3
            if base_down and (others_up or not only_base):
                chosen = T
                break
        if chosen is not None:
            break
    if chosen is None:
        log.warning("no stable pose of the item rests on %s; using the base part's own stable pose", base_part)
        chosen = _stable_poses(meshes[base_part])[0][0]
    pts = transform_points(chosen, item_pts)
    chosen = chosen.copy()
    chosen[:2, 3] -= (pts[:, :2].min(axis=0) + pts[:, :2].max(axis=0)) / 2
    chosen[2, 3] -= transform_points(chosen, base_pts)[:, 2].min()  # base part exactly on the table
    return chosen


def random_layout(
    meshes: Mapping[str, MeshLike],
    cell: CellConfig,
    seed: int,
    base_part: str | None = None,
    gap: float = 0.03,
    max_tries: int = 400,
    racks: bool = True,
) -> dict[str, np.ndarray]:
    """T_world_mesh per part: stable resting poses on the table top (z = 0), footprints `gap` apart, each part's
    centre reachable by both arms (else, when the shared band is full, by one). Boards other than the base stand
    in the cell's racks when it has any (`racks`). Deterministic for a seed. Raises ValueError when the parts do
    not fit."""
    rng = np.random.default_rng(seed)
    ms = {pid: _as_mesh(m) for pid, m in meshes.items()}
    lo, hi, reach, min_dist = reachable_region(cell)
    placed: dict[str, np.ndarray] = {}
    boxes: list[np.ndarray] = []
    if base_part is not None:
        if base_part not in ms:
            raise ValueError(f"base part {base_part!r} is not among the meshes")
        T = base_resting_pose(ms, base_part)
        T = _rot_z(float(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]))) @ T
        placed[base_part] = T
        # keep the whole assembled item's footprint clear: the other parts are put together above the base
        item_pts = np.concatenate([transform_points(T, np.asarray(m.vertices)) for m in ms.values()])
        boxes.append(_footprint(item_pts, gap))
    if racks and cell.racks:
        # flat, thin parts stand in the board racks (the paper's fixture), taken along their thin top edge
        boards = {pid: m for pid, m in ms.items() if pid not in placed and is_board(m)}
        if boards:
            # where each board goes in the item assembled on the base (all parts share the item's frame)
            goals = None if base_part is None else {
                pid: transform_points(placed[base_part], np.asarray(m.vertices)).mean(axis=0)[:2]
                for pid, m in boards.items()}
            placed.update(place_boards(boards, cell, rng, goals))
    # biggest parts first: they are the hardest to fit
    order = sorted((pid for pid in ms if pid not in placed), key=lambda k: -float(np.prod(ms[k].extents)))
    for pid in order:
        mesh = ms[pid]
        T_stable, prob = _stable_poses(mesh)
        verts = np.asarray(mesh.vertices)
        for attempt in range(max_tries):
            # the band both arms reach is narrow; late tries accept one arm's reach rather than fail the layout
            both = attempt < (3 * max_tries) // 4
            T0 = T_stable[rng.choice(len(T_stable), p=prob)]
            if _stands_on_end(mesh, T0):
                T0 = next((Ts for Ts in T_stable if not _stands_on_end(mesh, Ts)), T0)
            T = _rot_z(rng.uniform(-np.pi, np.pi)) @ T0
            pts = transform_points(T, verts)
            centre = (pts[:, :2].min(axis=0) + pts[:, :2].max(axis=0)) / 2
            xy = rng.uniform(lo, hi)
            T[:2, 3] += xy - centre
            pts = transform_points(T, verts)
            box = _footprint(pts, gap / 2)
            if np.any(box[:2] + gap / 2 < lo) or np.any(box[2:] - gap / 2 > hi):
                continue
            if not _reachable(xy, cell, reach, min_dist, both):
                continue
            if any(_overlap(box, b) for b in boxes):
                continue
            T[2, 3] -= pts[:, 2].min()
            if not both:
                log.warning("part %s placed where only one arm reaches it", pid)
            placed[pid] = T
            boxes.append(box)
            break
        else:
            raise ValueError(f"could not place part {pid!r} on the table after {max_tries} tries")
    return {pid: placed[pid] for pid in ms}
