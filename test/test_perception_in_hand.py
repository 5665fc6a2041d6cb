"""Perception looks at a part in the gripper (`Identifier.locate`): found where it really sits, from a prior a few mm
and a degree off (the grasp moved it, or perception had it off), and not confirmed far from where it should be.

The scene is the main job's first leg lifted by the right arm (session 7, sim poses and joints after the lift),
rebuilt in CellWorld with the gripper closed and D435-like depth noise.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from m2s_ros.core.assembly.prepare import materialise_item
from m2s_ros.core.cell_config import CellConfig
from m2s_ros.core.geometry import pose_from_json, transform_points
from m2s_ros.core.perception.depth_noise import apply_depth_noise
from m2s_ros.core.perception.identify import Identifier
from m2s_ros.core.perception.segment import params_for_cell
from m2s_ros.core.sim.world import CellWorld

ARM = "right_arm"
Q_LIFTED = [0.511, 0.4511, -1.462, 0.0, 1.0159, 0.6537]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    cell = CellConfig.load()
    _item, d = materialise_item("generated:demo_stool", tmp_path_factory.mktemp("items"))
    mesh = str(d / "parts" / "01.obj")
    with CellWorld(cell, cache_dir=tmp_path_factory.mktemp("cache")) as w:
        for name in w.arms:
            w.set_joints(name, cell.raw["arms"][name]["clear"])
        w.set_joints(ARM, Q_LIFTED)
        w.set_gripper(ARM, True, teleport=True)
        T_tool = w.tool_pose(ARM)
        # the leg across the closed fingers, at its middle (a top-down stick grasp), hanging in the air
        T = np.eye(4)
        T[:3, :3] = T_tool[:3, :3] @ Rotation.from_euler("y", 90, degrees=True).as_matrix()
        T[:3, 3] = T_tool[:3, 3]
        T = T @ _centre_frame(mesh)
        w.spawn_part("p1", mesh, T, static=True)
        _rgb, depth, _seg, K = w.render_camera(noise=False)
    depth = apply_depth_noise(depth, K, np.random.default_rng(0))
    ident = Identifier(segment_params=params_for_cell(cell))
    ident.set_bodies([{"id": "leg", "meshes": [{"path": mesh}]}])
    return ident, depth, K, cell.camera.pose_world(), T, mesh


def _centre_frame(mesh: str) -> np.ndarray:
    import trimesh

    T = np.eye(4)
    T[:3, 3] = -trimesh.load(mesh).bounds.mean(axis=0)
    return T


def _off(T: np.ndarray, d_m: list[float], deg: float) -> np.ndarray:
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec(np.radians(deg) * np.array([0.6, 0.8, 0.0])).as_matrix()
    D[:3, 3] = d_m
    return D @ T


def _centre_error(A: np.ndarray, B: np.ndarray, mesh: str) -> float:
    import trimesh

    c = trimesh.load(mesh).bounds.mean(axis=0)[None]
    return float(np.linalg.norm(transform_points(A, c) - transform_points(B, c)))


def test_a_held_part_is_found_where_it_sits_from_a_prior_a_few_mm_off(scene) -> None:
    ident, depth, K, T_cam, truth, mesh = scene
    prior = _off(truth, [0.004, -0.003, 0.002], 1.0)
    found = ident.locate(depth, K, T_cam, "leg", prior)
    assert found.T_world_body is not None, found.reason
    assert _centre_error(found.T_world_body, truth, mesh) < 0.5 * _centre_error(prior, truth, mesh)
    assert _centre_error(found.T_world_body, truth, mesh) < 0.0025
    assert found.to_json()["found"] and found.shift_m > 0.002


def test_a_part_far_from_where_it_should_be_is_not_confirmed(scene) -> None:
    ident, depth, K, T_cam, truth, _mesh = scene
    found = ident.locate(depth, K, T_cam, "leg", _off(truth, [0.0, 0.12, 0.0], 0.0))
    assert found.T_world_body is None and found.reason
    assert not found.to_json()["found"] and "pose" not in found.to_json()


def test_an_unknown_body_is_refused(scene) -> None:
    ident, depth, K, T_cam, truth, _mesh = scene
    with pytest.raises(KeyError):
        ident.locate(depth, K, T_cam, "no_such_body", truth)
