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

RACK_MAX_HEIGHT = 0.40  # m, the tallest a part may stand in a rack
LAYOUT_VERSION = 3  # bump when a change of this module moves where parts are laid out (cached layouts are redrawn)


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


def _lies_in_item(mesh: trimesh.Trimesh, up: np.ndarray) -> bool:
    """A board that lies flat in the item built on the base and that, lying flat, has a bar to take from above (an
    open frame: SUNDVIK's second side frame, which goes on top of the chair on its side): it lies on the table as
    it goes in, not in a rack (from a rack's top edge the wrist would have to turn it flat)."""
    from m2s_ros.core.planning.grasps import box_shape, member_grasps

    _, V, _, _ = box_shape(np.asarray(mesh.vertices, float))
    u = np.asarray(up, float) / np.linalg.norm(up)
    if abs(float(V[:, 2] @ u)) < 0.9:
        return False
    # the board turned so that `up` is up, as its member grasps would see it on the table
    R = trimesh.geometry.align_vectors(u, [0.0, 0.0, 1.0])
    return bool(member_grasps(transform_points(R, sample_surface(mesh, 2048, seed=0)[0])))


def _stands_in_item(mesh: trimesh.Trimesh, up: np.ndarray, max_height: float = RACK_MAX_HEIGHT,
                    max_thickness: float = 0.045) -> bool:
    """A stick whose long axis is vertical in the item built on the base, short enough to stand in a rack slot."""
    from m2s_ros.core.planning.grasps import GraspSettings, box_shape, classify

    _, V, ext, _ = box_shape(np.asarray(mesh.vertices, float))
    return bool(classify(ext, GraspSettings()) == "stick" and ext[0] <= max_height and ext[2] <= max_thickness
                and abs(float(V[:, 0] @ np.asarray(up, float))) > 0.9 * np.linalg.norm(up))


def upright_rotations(mesh: trimesh.Trimesh, band: float = 0.04, seed: int = 0, up: np.ndarray | None = None,
                      max_height: float | None = None) -> list[np.ndarray]:
    """Rotations (4x4, no translation) standing a board on an edge in a rack: thinnest axis across the slot (y),
    the middle axis up (on its long edge), or the longest where `up` asks for it, within `max_height`.

    `up`: the mesh-frame direction that points up at the board's target (the assembled item on the base). A board
    presented already turned as it is inserted keeps the tool top-down all the way: on its side the chair's backrest
    goes in with its long axis vertical, and from a top edge grasp on its long edge the wrist would have to turn a
    quarter about the board's thickness. Without `up`: on the long edge, the sign choices with the most material
    along the top edge (where the gripper takes it) first."""
    from m2s_ros.core.planning.grasps import box_shape

    _, V, ext, _ = box_shape(np.asarray(mesh.vertices, float))
    pts = sample_surface(mesh, 600, seed=seed)[0]
    up_hint = None if up is None else np.asarray(up, float) / np.linalg.norm(up)
    out = []
    # (world axis of the longest, the middle, the thinnest box axis): on the long edge, or on the short one
    for stand in ((0, 2, 1), (2, 0, 1)):
        if stand[1] == 0 and (up_hint is None or (max_height is not None and ext[0] > max_height)):
            continue
        E = np.zeros((3, 3))
        for k, w in enumerate(stand):
            E[w, k] = 1.0
        for sx, sz in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
            W = V * np.array([sx, sz, 1.0])
            R = E @ W.T
            if np.linalg.det(R) < 0:  # the thin axis' sign is free: keep a proper rotation
                W[:, 2] *= -1
                R = E @ W.T
            z = pts @ R[2]
            top_share = float(np.mean(z > z.max() - band))
            # the mesh axis that points up in the rack, against the one that points up at the target
            match = 0.0 if up_hint is None else float(R[2] @ up_hint)
            T = np.eye(4)
            T[:3, :3] = R
            out.append((-round(match, 2), -round(top_share, 2), len(out), T))
    out.sort(key=lambda t: t[:3])
    return [T for *_, T in out]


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
                 targets: Mapping[str, np.ndarray] | None = None, clearance: float = 0.003,
                 max_height: float = RACK_MAX_HEIGHT,
                 up: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """T_world_mesh of each board that fits a free rack slot (thickness + clearance within the slot's width,
    length within the rack's plus 5 cm each side); thick boards first, into the narrowest slot that takes them,
    in the rack nearest the board's place in the assembled item (`targets`: xy per board) when it has one free:
    the arm that reaches that rack then reaches the board's slot too, with no hand-over. `up`: the mesh-frame
    direction that is up in the assembled item on the base (`upright_rotations`)."""
    from m2s_ros.core.planning.grasps import box_shape

    racks = {r.name: r for r in cell.racks}
    free = rack_slots(cell)
    out: dict[str, np.ndarray] = {}
    shown: list[tuple] = []  # (rack, slot index, x from, x to in the slot frame, height) of each board placed
    shapes = {pid: box_shape(np.asarray(m.vertices, float))[2] for pid, m in ms.items()}
    def sided(k: str) -> bool:  # its place is off the centre line: one rack is better for it
        g = None if targets is None else targets.get(k)
        return g is not None and abs(float(g[0])) > 0.05

    # boards that need a given rack first, then thick before thin (the wide slots are few)
    for pid in sorted(ms, key=lambda k: (not sided(k), -shapes[k][2], k)):
        R = upright_rotations(ms[pid], up=up, max_height=max_height)[0]
        ext = np.ptp(transform_points(R, np.asarray(ms[pid].vertices, float)), axis=0)  # along, across, up
        ext = np.array([ext[0], ext[2], ext[1]])  # as the box's: along the slot, up, across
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
        # and no board may hide another: a slot with a clear view at the end stop, else at the rack's other end
        # (SUNDVIK's seat, as tall as the backrest behind it, stands at the other end); else as before
        clear = {id(s): e for s in fits if (e := _clear_end(s, ext, racks[s[0]], shown)) is not None}
        slot = max([s for s in fits if id(s) in clear] or fits,
                   key=lambda s: (s[1] if tall else -s[1], float(rng.random())))
        free.remove(slot)
        stop_x = clear.get(id(slot), racks[slot[0]].stop_x())
        out[pid] = board_in_rack(ms[pid], slot[2], R, stop_x=stop_x)
        half = ext[0] / 2
        x = 0.0 if stop_x is None else stop_x - np.sign(stop_x) * half
        shown.append((slot[0], slot[1], x - half, x + half, float(ext[1])))
    return out


def _clear_end(slot: tuple, ext: np.ndarray, rack, shown: list[tuple], hides: float = 0.08,
               overlap: float = 0.01) -> float | None:
    """Slot-frame x of the end a board stands against (the end stop, else the rack's other end) where it neither
    hides a board behind it nor is hidden by one in front (in one rack, slot index grows away from the camera); a
    board hides one behind it where it covers over half its length and is not `hides` lower. None when neither end
    is clear."""
    stop = rack.stop_x()
    ends = [None] if stop is None else [stop, -float(np.sign(stop)) * (rack.length / 2 - 0.005)]
    half = ext[0] / 2
    for end in ends:
        x = 0.0 if end is None else end - np.sign(end) * half
        lo, hi = x - half, x + half
        bad = False
        for r, k, a, b, h in shown:
            if r != slot[0] or min(hi, b) - max(lo, a) <= overlap:
                continue
            (front_h, back_h), back_len = ((h, ext[1]), hi - lo) if k < slot[1] else ((ext[1], h), b - a)
            # a narrow rail in front of a frame hides only a strip of it
            if front_h > back_h - hides and min(hi, b) - max(lo, a) > 0.5 * back_len:
                bad = True
        if not bad:
            return end
    return None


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
    # surface samples, to weigh how much of the item's footprint is the base's
    samples = {k: sample_surface(m, max(50, int(4e4 * m.area)), seed=0)[0] for k, m in meshes.items()}
    chosen = None
    # best: the base part alone touches the table (it carries the item); next: it carries most of the
    # footprint (SUNDVIK on its side: the seat's 10 mm edge is flush with the side frame's face); else: it touches
    # the table among others
    for tier in ("only", "most", "among"):
        for T in T_all:
            zmin_item = transform_points(T, item_pts)[:, 2].min()
            base_down = transform_points(T, base_pts)[:, 2].min() <= zmin_item + 2e-3
            others_up = len(other_pts) == 0 or transform_points(T, other_pts)[:, 2].min() > zmin_item + 2e-3
            if tier == "most" and base_down and not others_up:
                low = {k: int(np.sum(transform_points(T, p)[:, 2] <= zmin_item + 2e-3)) for k, p in samples.items()}
                base_down = low[base_part] >= 0.75 * sum(low.values())
            if base_down and (others_up or tier != "only"):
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
        # flat, thin parts stand in the board racks (the paper's fixture), taken along their thin top edge; so do
        # sticks that stand upright in the item built on the base (SUNDVIK's rails, the chair on its side): taken
        # from above at their top end, they go in with the tool top-down
        up = None if base_part is None else placed[base_part][2, :3]  # the world's z in the item's frame
        boards = {pid: m for pid, m in ms.items() if pid not in placed and (
            (is_board(m) and not (up is not None and _lies_in_item(m, up))) or (up is not None and _stands_in_item(m, up)))}
        if boards:
            # where each board goes in the item assembled on the base (all parts share the item's frame)
            goals = None if base_part is None else {
                pid: transform_points(placed[base_part], np.asarray(m.vertices)).mean(axis=0)[:2]
                for pid, m in boards.items()}
            placed.update(place_boards(boards, cell, rng, goals, up=up))
    # biggest parts first: they are the hardest to fit
    order = sorted((pid for pid in ms if pid not in placed), key=lambda k: -float(np.prod(ms[k].extents)))
    for pid in order:
        mesh = ms[pid]
        T_stable, prob = _stable_poses(mesh)
        square = base_part is not None and is_board(mesh) and _lies_in_item(mesh, placed[base_part][2, :3])
        if square:
            # as it goes in, up to a turn about the vertical: a top-down grasp cannot turn it over
            T_stable, prob = np.eye(4)[None].copy(), np.ones(1)
            T_stable[0, :3, :3] = placed[base_part][:3, :3]
            T_stable[0, 2, 3] = -transform_points(T_stable[0], np.asarray(mesh.vertices))[:, 2].min()
        verts = np.asarray(mesh.vertices)
        for attempt in range(max_tries):
            # the band both arms reach is narrow; late tries accept one arm's reach rather than fail the layout
            both = attempt < (3 * max_tries) // 4
            T0 = T_stable[rng.choice(len(T_stable), p=prob)]
            if _stands_on_end(mesh, T0):
                T0 = next((Ts for Ts in T_stable if not _stands_on_end(mesh, Ts)), T0)
            # a frame as large as the base fits beside it only square to the table
            yaw = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2]) + rng.uniform(-0.05, 0.05) if square else \
                rng.uniform(-np.pi, np.pi)
            T = _rot_z(float(yaw)) @ T0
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
