"""Synthetic perception scenes for tests and evaluation: test parts, furniture parts as bodies, table layouts.

Meshes are written as OBJ into a folder (PyBullet and the detector both load files, as in the cell). Parts are
kept in their *mesh frame* (the assembled item's frame), so their geometry is off the origin like real items.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from m2s_ros.core.geometry import transform_points

log = logging.getLogger(__name__)


def _T(xyz: tuple[float, float, float] = (0.0, 0.0, 0.0), rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
       ) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    T[:3, 3] = xyz
    return T


def write_test_parts(folder: str | Path) -> list[dict[str, Any]]:
    """A stick, a board, a block and a second (identical) stick, placed as if in an item's assembled frame."""
    import trimesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    defs = [
        ("stick_a", (0.40, 0.04, 0.04), _T((0.1, -0.2, 0.3), (0, np.pi / 2, 0))),
        ("board", (0.35, 0.30, 0.02), _T((0.0, 0.0, 0.45))),
        ("block", (0.20, 0.15, 0.10), _T((-0.3, 0.1, 0.05), (0, 0, 0.3))),
        ("stick_b", (0.40, 0.04, 0.04), _T((-0.1, 0.2, 0.3), (0, np.pi / 2, 0))),
    ]
    specs = []
    for name, size, T in defs:
        m = trimesh.creation.box(size)
        m.apply_transform(T)
        path = folder / f"{name}.obj"
        m.export(str(path))
        specs.append({"id": name, "name": name, "meshes": [{"path": str(path)}]})
    return specs


def write_unknown_object(folder: str | Path) -> str:
    """A cylinder that is none of the test parts (an 'unknown object')."""
    import trimesh

    path = Path(folder) / "unknown_cylinder.obj"
    trimesh.creation.cylinder(radius=0.05, height=0.12, sections=32).export(str(path))
    return str(path)


def item_bodies(item: Any, folder: str | Path) -> list[dict[str, Any]]:
    """Write an Item's part meshes (assembled frame) as OBJ files; one body spec per part."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    specs = []
    for i, m in enumerate(item.meshes):
        path = folder / f"{i:02d}.obj"
        m.export(str(path))
        name = item.part_names[i] if i < len(item.part_names) else f"part_{i:02d}"
        specs.append({"id": f"{i:02d}", "name": name, "meshes": [{"path": str(path)}]})
    return specs


def lying_pose(vertices: np.ndarray, yaw: float, xy: tuple[float, float], flip: bool = False) -> np.ndarray:
    """T_world_mesh that lays a part flat (its thinnest PCA axis up) at yaw, centred at xy, resting on z = 0."""
    from m2s_ros.core.geometry import pca_canonical_frame

    T_mc = pca_canonical_frame(vertices)
    R = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    R[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    if flip:
        R[:3, :3] = R[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T = R @ np.linalg.inv(T_mc)
    pts = transform_points(T, vertices)
    T[:2, 3] += np.asarray(xy) - (pts[:, :2].min(0) + pts[:, :2].max(0)) / 2
    T[2, 3] -= pts[:, 2].min()
    return T


class LayoutError(ValueError):
    """The parts do not fit; `part` is the one that could not be placed."""

    def __init__(self, part: str):
        super().__init__(f"could not place {part} without overlap")
        self.part = part


def _footprint_cells(vertices: np.ndarray, T: np.ndarray, cell: float, grow: int) -> set[tuple[int, int]]:
    """Grid cells under a part's convex xy outline (1 cell = `cell` metres), grown by `grow` cells."""
    import cv2

    pts = transform_points(T, vertices)[:, :2]
    hull = cv2.convexHull(np.round(pts / cell).astype(np.int32))
    lo = hull.reshape(-1, 2).min(0) - grow - 1
    hi = hull.reshape(-1, 2).max(0) + grow + 2
    img = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
    cv2.fillConvexPoly(img, hull.reshape(-1, 2) - lo, 1)
    if grow > 0:
        img = cv2.dilate(img, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
    ys, xs = np.nonzero(img)
    return set(zip((xs + lo[0]).tolist(), (ys + lo[1]).tolist()))


def simple_layout(vertices: Mapping[str, np.ndarray], rng: np.random.Generator,
                  lo: tuple[float, float] = (-0.45, -0.3), hi: tuple[float, float] = (0.45, 0.3),
                  gap: float = 0.03, max_tries: int = 1000,
                  keep_out: tuple[tuple[float, float, float], ...] = ()) -> dict[str, np.ndarray]:
    """Parts lying flat at random yaw inside [lo, hi], outlines `gap` apart, clear of the `keep_out` discs
    (x, y, radius: the arm bases); LayoutError if they do not fit."""
    placed: dict[str, np.ndarray] = {}
    cell = 0.01
    occupied: set[tuple[int, int]] = set()
    lo_a, hi_a = np.asarray(lo), np.asarray(hi)
    order = sorted(vertices, key=lambda k: -float(np.prod(np.ptp(vertices[k], axis=0)[:2] + 1e-3)))
    for pid in order:
        v = vertices[pid]
        for _ in range(max_tries):
            T = lying_pose(v, rng.uniform(-np.pi, np.pi), tuple(rng.uniform(lo_a, hi_a)), bool(rng.random() < 0.5))
            pts = transform_points(T, v)[:, :2]
            if np.any(pts.min(0) < lo_a) or np.any(pts.max(0) > hi_a):
                continue
            cells = _footprint_cells(v, T, cell, 0)
            if keep_out:
                xy = cell * np.array(sorted(cells), float)
                if any(np.min(np.hypot(xy[:, 0] - x, xy[:, 1] - y)) < r + gap for x, y, r in keep_out):
                    continue
            grown = _footprint_cells(v, T, cell, int(np.ceil(gap / cell)))
            if grown & occupied:
                continue
            placed[pid] = T
            occupied |= cells
            break
        else:
            raise LayoutError(pid)
    return placed
