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

log = logging.getLogger(__name__)

MeshLike = trimesh.Trimesh | str | Path


def _as_mesh(m: MeshLike) -> trimesh.Trimesh:
    return m if isinstance(m, trimesh.Trimesh) else trimesh.load(str(m), force="mesh")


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


def reachable_region(cell: CellConfig, margin: float = 0.05, reach: float = 0.68, min_dist: float = 0.2
                     ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(lo_xy, hi_xy, reach, min_dist): the table area (less a margin) and the radial band around every arm base
    that both arms reach with a top-down grasp (measured with PyBullet IK: 0.70 m from the base axis at table
    height; a margin is kept for wrist orientation)."""
    half = np.asarray(cell.table_size[:2], float) / 2 - margin
    return -half, half, reach, min_dist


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
) -> dict[str, np.ndarray]:
    """T_world_mesh per part: stable resting poses on the table top (z = 0), footprints `gap` apart, each part's
    centre reachable by both arms (else, when the shared band is full, by one). Deterministic for a seed.
    Raises ValueError when the parts do not fit."""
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
