"""Bad input at the edge of the nodes (issue 14's cases): each is refused with its own code, nothing it would
poison is kept, no file outside the roots is read or written, and the nodes keep working. One bring-up of cell_sim,
motion_planner, manual_planner and scene_perception in ROS_DOMAIN_ID 62."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.integration
rclpy = pytest.importorskip("rclpy")

from m2s_ros.core.cell_config import REPO_ROOT, CellConfig  # noqa: E402
from m2s_ros.core.geometry import make_pose, pose_to_json  # noqa: E402
from m2s_ros.ros.testing import running_cell  # noqa: E402

DOMAIN = 62
CELL = CellConfig.load()
FAR = {"position": [1e300, 0.0, 0.0], "orientation": [0.0, 0.0, 0.0, 1.0]}


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("faults")
    with running_cell(nodes=["cell_sim", "motion_planner", "manual_planner", "scene_perception"], domain_id=DOMAIN,
                      run_dir=run_dir) as c:
        yield c


@pytest.fixture(scope="module")
def box(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "box.obj"
    trimesh.creation.box([0.03, 0.03, 0.03]).export(path)
    return str(path)


@pytest.fixture()
def outside(tmp_path_factory):
    """A folder outside every root (under the repository's parent, not its runs/): a canary to read or overwrite."""
    d = REPO_ROOT.parent / f".m2s_canary_{DOMAIN}"
    d.mkdir(exist_ok=True)
    (d / "secret.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n")
    yield d
    for f in d.iterdir():
        f.unlink()
    d.rmdir()


def _err(cell, service: str, payload, timeout: float = 20.0) -> dict:
    rep = cell.call_json(service, payload, timeout=timeout, check=False) if isinstance(payload, dict) else \
        cell.call_json_raw(service, payload, timeout=timeout)
    assert rep["ok"] is False, rep
    return rep["error"]


def test_set_joints_refuses_out_of_limit_and_huge_requests(cell):
    home = CELL.arms["left_arm"].home.tolist()
    e = _err(cell, "/sim/set_joints", {"arm": "left_arm", "positions": [1e300] * 6})
    assert e["code"] == "joint_limit" and "left_joint1" in e["message"]
    assert _err(cell, "/sim/set_joints", {"arm": "left_arm", "positions": [100.0] + home[1:]})["code"] == "joint_limit"
    t0 = time.monotonic()
    e = _err(cell, "/sim/set_joints", json.dumps({"arm": "left_arm", "positions": [0.1] * 1_000_000}))
    assert e["code"] == "too_large" and time.monotonic() - t0 < 10.0
    assert _err(cell, "/sim/set_joints", "[" * 50_000 + "]" * 50_000)["code"] == "too_deep"
    assert _err(cell, "/sim/set_joints", '{"arm": "left_arm", "positions": [NaN, 0, 0, 0, 0, 0]}')["code"] == "not_finite"
    st = cell.call_json("/sim/status", {})
    assert st["steps"] > 0  # still stepping
    cell.call_json("/sim/set_joints", {"arm": "left_arm", "positions": home})


def test_spawn_refuses_far_parts_huge_ids_and_outside_meshes(cell, box, outside):
    pose = pose_to_json(make_pose([0.0, 0.1, 0.0155]))
    good = {"id": "ok_part", "mesh": box, "pose": pose}
    e = _err(cell, "/sim/spawn", {"parts": [good, {"id": "far", "mesh": box, "pose": FAR}]})
    assert e["code"] == "outside_workspace"
    assert _err(cell, "/sim/spawn", {"parts": [{**good, "id": "x" * (5 * 2**20)}]})["code"] == "too_large"
    e = _err(cell, "/sim/spawn", {"parts": [{**good, "mesh": str(outside / "secret.obj")}]})
    assert e["code"] == "path_refused" and "runs" in e["message"]  # names the roots
    assert _err(cell, "/sim/spawn", {"parts": [{**good, "mesh": "/dev/zero"}]})["code"] in ("path_refused", "not_a_file")
    assert cell.call_json("/sim/status", {})["parts"] == []  # all or nothing: the good part was not added either


def test_snapshot_writes_only_under_the_run_root(cell, outside, tmp_path):
    e = _err(cell, "/sim/snapshot", {"path": str(outside / "x.png")})
    assert e["code"] == "path_refused"
    assert _err(cell, "/sim/snapshot", {"path": "../../x.png"})["code"] == "path_refused"
    assert _err(cell, "/sim/snapshot", {"path": str(tmp_path / "x.txt")})["code"] == "bad_request"
    assert not (outside / "x.png").exists() and not (REPO_ROOT.parent.parent / "x.png").exists()
    out = tmp_path / "deep" / "snap.png"
    cell.call_json("/sim/snapshot", {"path": str(out)}, timeout=30)
    assert out.stat().st_size > 1000


def test_a_poisoned_scene_is_refused_and_the_last_scene_kept(cell, outside, tmp_path):
    box_v = (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * 0.015).tolist()
    part = {"id": "block", "pose": pose_to_json(make_pose([0.3, 0.3, 0.015])), "meshes": [{"vertices": box_v}]}
    good = cell.call_json("/motion_planner/set_scene", {"parts": [part]}, timeout=30)
    assert good["parts"] == ["block"] and good["scene_id"]
    e = _err(cell, "/motion_planner/set_scene", {"parts": [part, {**part, "id": "far", "pose": FAR}]})
    assert e["code"] == "outside_workspace"
    bad_mesh = {**part, "id": "m", "meshes": [{"path": str(outside / "secret.obj")}]}
    assert _err(cell, "/motion_planner/set_scene", {"parts": [bad_mesh]})["code"] == "path_refused"
    (tmp_path / "dir.obj").mkdir()
    for path, code in ((tmp_path / "dir.obj", "not_a_file"), (tmp_path / "none.obj", "not_found")):
        assert _err(cell, "/motion_planner/set_scene",
                    {"parts": [{**part, "meshes": [{"path": str(path)}]}]})["code"] == code
    e = _err(cell, "/motion_planner/set_scene", {"parts": [{**part, "meshes": [{"vertices": [[0, 0, 1e300]] * 4}]}]})
    assert e["code"] == "out_of_range"
    e = _err(cell, "/motion_planner/plan_move", {"arm": "left_arm", "goal_joints": [100.0, 0, 0, 0, 0, 0]})
    assert e["code"] == "joint_limit"
    # the planner still plans in the last good scene (the far part was never committed)
    move = cell.call_json("/motion_planner/plan_move", {"arm": "left_arm", "goal_joints": [0.3, -0.5, -0.7, 0.0, 1.2, 0.0]},
                          timeout=90)
    assert move["segments"][0]["trajectory"]["points"]
    assert move["scene_id"] == good["scene_id"]  # the plan names the scene it was made in


def test_planner_and_perception_read_only_under_their_roots(cell, outside):
    e = _err(cell, "/manual_planner/plan", {"item": "Chair/tobias", "scene_image": "/etc/passwd"})
    assert e["code"] == "path_refused" and "cannot read scene image" in e["message"]
    assert _err(cell, "/manual_planner/plan", {"job": "/etc/passwd"})["code"] == "path_refused"
    assert _err(cell, "/manual_planner/plan", {"job": "../../../../etc/hostname"})["code"] in ("path_refused", "not_found")
    assert _err(cell, "/manual_planner/plan", {"item": "Chair/tobias", "dataset": str(outside)})["code"] == "path_refused"
    e = _err(cell, "/perception/detect", {"bodies": [{"id": "s", "meshes": [{"path": str(outside / "secret.obj")}]}]})
    assert e["code"] == "path_refused"
    e = _err(cell, "/perception/detect", {"bodies": [{"id": "s", "meshes": [{"path": "/dev/zero"}]}]})
    assert e["code"] in ("path_refused", "not_a_file")
    for node in ("cell_sim", "motion_planner", "manual_planner", "scene_perception"):
        assert cell.orchestrator.node(node).alive() and cell.call_trigger(f"/{node}/health")[0]
