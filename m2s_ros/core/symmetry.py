"""Rigid symmetries of a shape: the transforms S with S(shape) == shape. The one detector, used by the simulated
world's design (fastening), the assembly runner (symmetric targets), perception (pose errors modulo symmetry,
hypotheses) and the pose evaluations.

A square leg placed upside down is the same leg in the same place. Hand-written: no library offers a shape's
symmetry group (trimesh's `Trimesh.symmetry` reads only the inertia tensor, which calls a square stick a body of
revolution). The candidates are the 24 axis-permuting rotations of two frames: the PCA frame and the vertices'
minimum-volume box frame (a square board has equal in-plane variances, so its PCA axes may lie anywhere in the
plane and the PCA frame alone misses its flips; the box frame's axes lie along its edges). A candidate is kept when
98 % of the moved surface samples lie within `max(tol * extent, 1.5 * spacing)` of the unmoved ones, and is then
snapped onto the vertices (ICP with Kabsch), so that it is exact. It must then turn the box onto itself: that floor is
looser than a slender part's cross-section, and a square stick's PCA axes may lie at any angle in it.
"""
from __future__ import annotations

import logging
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree

from m2s_ros.core.geometry import AXIS_ROTATIONS, invert, pca_canonical_frame, rigid_fit, transform_points

log = logging.getLogger(__name__)


def refine_symmetry(S: np.ndarray, vertices: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Snap an approximate symmetry to the exact one: the vertices map onto vertices (ICP with Kabsch)."""
    if np.allclose(S, np.eye(4), atol=1e-9):
        return np.eye(4)
    tree = cKDTree(vertices)
    for _ in range(iterations):
        moved = transform_points(S, vertices)
        _, idx = tree.query(moved)
        S = rigid_fit(vertices, vertices[idx])
    return S


def shape_symmetries(vertices: np.ndarray, samples: np.ndarray | None = None, tol: float = 0.02,
                     spacing: float = 0.0) -> list[np.ndarray]:
    """Rigid symmetries of a shape (identity first), in the frame of its vertices.

    `samples`: surface points (vertices alone are too sparse on large faces); `tol` relative to the extent;
    `spacing` (the samples' point spacing) sets a floor so sparse samples of large parts still match.
    """
    V = np.asarray(vertices, float)
    cloud = V if samples is None else np.vstack([np.asarray(samples, float), V])
    frames = [pca_canonical_frame(cloud)]
    box = None
    try:
        import trimesh

        to_origin, _ = trimesh.bounds.oriented_bounds(V)
        box = invert(np.asarray(to_origin, float))
        frames.append(box)
    except Exception as e:  # noqa: BLE001 - a degenerate hull: the PCA frame alone
        log.debug("oriented bounds failed: %s", e)
    found: list[np.ndarray] = [np.eye(4)]
    tree = cKDTree(cloud)
    extent = float(np.ptp(cloud, axis=0).max())
    limit = max(tol * extent, 1.5 * spacing)
    for T in frames:
        Ti = invert(T)
        for R in AXIS_ROTATIONS:
            S = np.eye(4)
            S[:3, :3] = R
            S = T @ S @ Ti
            if np.quantile(tree.query(transform_points(S, cloud))[0], 0.98) > limit:
                continue
            S = refine_symmetry(S, V)
            if box is not None and not _box_aligned(S, box):
                continue
            if not any(np.allclose(S, F, atol=1e-4 * max(1.0, extent)) for F in found):
                found.append(S)
    return found


def _box_aligned(S: np.ndarray, box: np.ndarray, max_deg: float = 3.0) -> bool:
    """Does S turn the shape's minimum-volume box onto itself (in the box frame, within `max_deg` of an axis
    permutation)? A square stick's PCA axes may lie at any angle in its cross-section: a flip about one 30 deg off
    its faces turns it 60 deg, yet moves its surface samples only a few mm, within the sampling floor of a 0.43 m
    leg. Layout seed 100 sampled two such, and the leg was pressed in 31 deg askew in their variant."""
    R = invert(box)[:3, :3] @ S[:3, :3] @ box[:3, :3]
    return bool(np.abs(R).max(axis=1).min() >= np.cos(np.radians(max_deg)))


_CACHE: dict[tuple, list[np.ndarray]] = {}


def mesh_symmetries(meshes: Any | Sequence[Any], n: int = 2048, seed: int = 0, tol: float = 0.02
                    ) -> list[np.ndarray]:
    """`shape_symmetries` of a trimesh, or of a body made of several (all in one frame), from about n evenly
    spaced surface samples; cached per shape (half a second each, and every run asks again for the same parts)."""
    from m2s_ros.core.mesh import even_surface_samples, mesh_key

    import trimesh

    mesh = meshes if isinstance(meshes, trimesh.Trimesh) else \
        (meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(list(meshes)))
    key = (mesh_key(mesh), n, seed, tol)
    if key not in _CACHE:
        pts, spacing = even_surface_samples(mesh, n, seed=seed)
        if len(_CACHE) > 256:
            _CACHE.clear()
        _CACHE[key] = shape_symmetries(np.asarray(mesh.vertices, float), pts, tol=tol, spacing=spacing)
    return [S.copy() for S in _CACHE[key]]
