"""Manual-camera-to-world alignment by a base component (Manual2Skill, Sec. IV-C).

T_world_cam = T_world_canon(base) @ inv(T_cam_canon(base)); each other component's canonical frame then has the
world target T_world_cam @ T_cam_canon(c), and its mesh frame T_world_canon(c) @ inv(T_mesh_canon(c)).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from m2s_ros.core.geometry import invert, rotation_geodesic


@dataclass(frozen=True)
class ComponentEstimate:
    """One component of a step: its body frame's world pose now, and the estimator's output for it."""

    id: str
    T_world_body: np.ndarray  # current world pose of the component's body frame
    T_body_canon: np.ndarray  # canonicalising transform (PCA frame of its cloud, in the body frame)
    T_cam_canon: np.ndarray  # estimated pose of the canonical frame in the manual step's camera frame


def manual_to_world(base: ComponentEstimate) -> np.ndarray:
    """T_world_cam from the base component (its world pose is trusted; its manual pose is estimated)."""
    T_world_canon = base.T_world_body @ base.T_body_canon
    return T_world_canon @ invert(base.T_cam_canon)


def world_targets(components: list[ComponentEstimate], base_id: str) -> dict[str, np.ndarray]:
    """Target world pose of every component's body frame (the base's target is where it already is)."""
    by_id = {c.id: c for c in components}
    if base_id not in by_id:
        raise ValueError(f"base component {base_id!r} is not among the step's components")
    for c in components:
        for name in ("T_world_body", "T_body_canon", "T_cam_canon"):
            if not np.all(np.isfinite(getattr(c, name))):
                raise ValueError(f"component {c.id}: {name} has non-finite values")
    T_world_cam = manual_to_world(by_id[base_id])
    out = {}
    for c in components:
        T_world_canon = T_world_cam @ c.T_cam_canon
        out[c.id] = T_world_canon @ invert(c.T_body_canon)
    out[base_id] = by_id[base_id].T_world_body.copy()
    return out


def choose_base(component_ids: list[str], fixed: set[str], sizes: dict[str, float]) -> str:
    """The component already fixed (fastened on the table), else the largest."""
    fixed_here = [c for c in component_ids if c in fixed]
    if fixed_here:
        return max(fixed_here, key=lambda c: sizes.get(c, 0.0))
    return max(component_ids, key=lambda c: sizes.get(c, 0.0))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error rad) between two poses."""
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), rotation_geodesic(T_a[:3, :3], T_b[:3, :3])
