"""The scene_perception node in its own process (ROS_DOMAIN_ID 35): detect/capture services and /scene/* topics.

The test plays the camera: it renders a table scene with the perception renderer (config camera) and publishes
colour, depth (32FC1) and camera_info, as cell_sim or a RealSense driver would.
"""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

DOMAIN = 35

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import trimesh

    from m2s_ros.core.cell_config import CellConfig
    from m2s_ros.core.perception import scenes
    from m2s_ros.core.perception.depth_noise import apply_depth_noise
    from m2s_ros.core.perception.render import SceneRenderer

    tmp = tmp_path_factory.mktemp("perception_node")
    specs = scenes.write_test_parts(tmp)
    present = [specs[0], specs[2]]  # a stick and the block
    verts = {s["id"]: np.asarray(trimesh.load(s["meshes"][0]["path"], force="mesh").vertices) for s in present}
    cell = CellConfig.load()
    from m2s_ros.core.perception.segment import params_for_cell

    layout = scenes.simple_layout(verts, np.random.default_rng(2), keep_out=params_for_cell(cell).exclude_discs)
    with SceneRenderer(cell.camera, cell.table_size) as r:
        view = r.render([(s["meshes"][0]["path"], layout[s["id"]]) for s in present])
    depth = apply_depth_noise(view.depth, view.K, np.random.default_rng(0))
    return {"specs": specs, "layout": layout, "view": view, "depth": depth, "tmp": tmp}


@pytest.fixture(scope="module")
def cell(scene):
    pytest.importorskip("rclpy")
    from sensor_msgs.msg import CameraInfo, Image

    from m2s_ros.ros.testing import running_cell

    view, depth = scene["view"], scene["depth"]
    with running_cell(nodes=["scene_perception"], domain_id=DOMAIN, run_dir=scene["tmp"] / "run") as c:
        pubs = {t: c.publisher(t, m) for t, m in (("/camera/color/image_raw", Image), ("/camera/depth/image_raw", Image),
                                                  ("/camera/color/camera_info", CameraInfo))}
        stop = threading.Event()

        def image(arr: np.ndarray, enc: str, bpp: int) -> Image:
            msg = Image()
            msg.header.frame_id = "camera_color_optical_frame"
            msg.height, msg.width = arr.shape[:2]
            msg.encoding, msg.is_bigendian, msg.step = enc, 0, arr.shape[1] * bpp
            msg.data = np.ascontiguousarray(arr).tobytes()
            return msg

        def camera() -> None:
            info = CameraInfo()
            info.width, info.height = view.depth.shape[1], view.depth.shape[0]
            info.k = [float(v) for v in view.K.reshape(-1)]
            while not stop.is_set():
                pubs["/camera/color/image_raw"].publish(image(view.rgb, "rgb8", 3))
                pubs["/camera/color/camera_info"].publish(info)
                pubs["/camera/depth/image_raw"].publish(image(depth.astype(np.float32), "32FC1", 4))
                stop.wait(0.2)

        th = threading.Thread(target=camera, daemon=True)
        th.start()
        try:
            yield c
        finally:
            stop.set()
            th.join(timeout=2.0)


def test_capture_before_any_request_says_why(cell) -> None:
    ok, msg = cell.call_trigger("/perception/capture", timeout=10.0)
    assert not ok and "detect" in msg


def test_detect_finds_parts_and_publishes(cell, scene) -> None:
    from geometry_msgs.msg import PoseArray
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from m2s_ros.core.geometry import make_pose
    from m2s_ros.core.perception.models import build_models, pose_errors
    from m2s_ros.core.schemas import validate
    from m2s_ros.ros.framework import QOS_LATCHED

    specs = scene["specs"]
    reply = cell.call_json("/perception/detect", {"bodies": specs}, timeout=60.0)
    validate(reply, "scene_parts")
    found = {p["id"]: p for p in reply["parts"]}
    assert set(found) == {"stick_a", "block"} or set(found) == {"stick_b", "block"}
    assert {m["id"] for m in reply["missing"]} == {"board"} | ({"stick_a", "stick_b"} - set(found))
    assert reply["mode"] == "registration" and reply["unknown"] == []
    gt_block = scene["layout"]["block"]
    p = found["block"]["pose"]
    t, r = pose_errors(make_pose(p["position"], p["orientation"]), gt_block, build_models([specs[2]])[0][0])
    assert t < 0.005 and np.degrees(r) < 3.0
    assert sorted(p["label"] for p in reply["parts"]) == [1, 2]

    parts = cell.wait_for_message("/scene/parts", String, timeout=10.0, qos=QOS_LATCHED)
    assert parts is not None
    payload = json.loads(parts.data)
    validate(payload, "scene_parts")
    poses = cell.wait_for_message("/scene/part_poses", PoseArray, timeout=10.0, qos=QOS_LATCHED)
    assert poses.header.frame_id == "world" and len(poses.poses) == len(payload["parts"])
    img = cell.wait_for_message("/scene/labeled_image", Image, timeout=10.0, qos=QOS_LATCHED)
    assert (img.width, img.height, img.encoding) == (640, 480, "rgb8")
    arr = np.frombuffer(bytes(img.data), np.uint8).reshape(480, 640, 3)
    assert not np.array_equal(arr, scene["view"].rgb)  # marks drawn


def test_capture_reuses_the_last_bodies(cell) -> None:
    ok, msg = cell.call_trigger("/perception/capture", timeout=60.0)
    assert ok, msg
    reply = json.loads(msg)
    assert len(reply["parts"]) == 2 and reply["schema"] == "scene_parts"


def test_bad_requests_get_clean_errors(cell) -> None:
    bad = cell.call_json("/perception/detect", {"bodies": [{"id": "x"}]}, timeout=10.0, check=False)
    assert bad["ok"] is False and bad["error"]["code"] == "bad_request"
    raw = cell.call_json_raw("/perception/detect", "{not json", timeout=10.0)
    assert raw["ok"] is False
    ghost = cell.call_json("/perception/detect", {"bodies": [{"id": "ghost", "meshes": [{"path": "/no/such.obj"}]}]},
                           timeout=60.0)
    assert ghost["parts"] == [] and ghost["missing"][0]["id"] == "ghost"
    assert "not found" in ghost["missing"][0]["reason"]
    assert len(ghost["unknown"]) == 2  # the stick and the block are now things nobody asked for
    ok, _ = cell.call_trigger("/scene_perception/health", timeout=10.0)
    assert ok


def test_locate_finds_a_body_near_its_prior_and_refuses_an_unknown_one(cell, scene) -> None:
    from m2s_ros.core.geometry import pose_from_json, pose_to_json
    from m2s_ros.core.schemas import validate
    from m2s_ros.ros.framework import JsonServiceError

    cell.call_json("/perception/detect", {"bodies": scene["specs"], "publish": False}, timeout=60.0)
    truth = scene["layout"]["block"]
    prior = truth.copy()
    prior[:3, 3] += [0.004, -0.003, 0.0]
    reply = cell.call_json("/perception/locate", {"body": "block", "prior": pose_to_json(prior)}, timeout=60.0)
    validate(reply, "locate_result")
    assert reply["found"] and 3.0 < reply["shift_mm"] < 7.0
    assert np.linalg.norm(pose_from_json(reply["pose"])[:3, 3] - truth[:3, 3]) < 0.002
    with pytest.raises(JsonServiceError) as e:
        cell.call_json("/perception/locate", {"body": "no_such_body", "prior": pose_to_json(truth)}, timeout=30.0)
    assert e.value.code == "unknown_body"


def test_compare_scores_where_a_body_is_above_where_it_is_not(cell, scene) -> None:
    """The verification's hypothesis test: on one image, the body at its true pose explains the image better than
    slid along its length or put where nothing is; each score in the request's order."""
    from m2s_ros.core.geometry import make_pose, pose_to_json
    from m2s_ros.core.schemas import validate

    stick = scene["specs"][0]["id"]
    cell.call_json("/perception/detect", {"bodies": scene["specs"], "publish": False}, timeout=60.0)
    truth = scene["layout"][stick]
    import trimesh
    v = np.asarray(trimesh.load(scene["specs"][0]["meshes"][0]["path"], force="mesh").vertices)
    axis = truth[:3, :3] @ np.eye(3)[int(np.argmax(np.ptp(v, axis=0)))]  # the stick's length, in the world
    slid = make_pose(0.05 * axis) @ truth
    away = make_pose((0.0, 0.0, 0.3)) @ truth  # in the air above it: nothing there
    reply = cell.call_json("/perception/compare", {"body": stick, "poses": [pose_to_json(T) for T in
                                                                              (truth, slid, away)]}, timeout=60.0)
    validate(reply, "compare_result")
    at, sl, aw = reply["scores"]
    assert at["score"] > sl["score"] > aw["score"], reply
    assert at["n_points"] >= 80 and aw["n_points"] == 0
