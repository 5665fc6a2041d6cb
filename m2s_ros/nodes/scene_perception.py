"""Node `scene_perception`: RGB-D -> part identities and 6D poses in `world`, and the Set-of-Marks scene image.

Subscribes `/camera/color/image_raw` (rgb8/bgr8), `/camera/depth/image_raw` (32FC1 metres, or 16UC1 mm),
`/camera/color/camera_info` (K; the config's intrinsics until one arrives). The camera pose in `world` comes from
config/cell.yaml (`cell.camera`, T_world_optical).

Services:
- `/perception/detect` (JSON, msg_schemas/detect_request.json): {bodies: [{id, name?, meshes: [{path, pose?}]}]}
  -> scene_parts (msg_schemas/scene_parts.json): parts found (id, label, name, mesh, pose = T_world_body,
  fitness, visible_fraction), unknown objects, missing bodies. Uses a frame received after the request.
- `/perception/capture` (Trigger): the same with the last requested bodies; the message is the JSON reply.
Publishes `/scene/parts` (JSON, transient-local), `/scene/part_poses` (PoseArray, `world`, in the order of
`parts`), `/scene/labeled_image` (Image rgb8, transient-local).

Parameters: PARAMS below (types, defaults, descriptions; `m2s param describe scene_perception NAME`); a
`scene_perception:` section in config/cell.yaml only overrides them. `frame_timeout_s` may change at run time.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import Pose, PoseArray
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger

from m2s_ros.core.geometry import pose_to_pq
from m2s_ros.core.paths import PathGuard
from m2s_ros.core.perception import imaging
from m2s_ros.core.perception.identify import Identifier, SceneResult
from m2s_ros.core.perception.segment import params_for_cell
from m2s_ros.core.perception.som import labeled_image
from m2s_ros.core.validate import InvalidInput, check_ids, check_pose
from m2s_ros.ros.framework import QOS_LATCHED, QOS_SENSOR, JsonServiceError, M2SNode, ParamSpec, dumps, run_node

MAX_BODIES = 256
QOS_CAMERA = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)

PARAMS = (
    ParamSpec("frame_timeout_s", 30.0, "s a capture waits for a depth image taken after the request (one camera "
              "period and a render, seconds on the loaded 2-core machine; 10 s ran out twice in 16 main-job runs); "
              "applies from the next capture",
              range=(0.1, 120.0), live=True),
    ParamSpec("oracle", False, "ORACLE mode, for evaluation only: candidates from the simulator's "
              "/sim/camera/segmentation instead of segmentation (replies say so)"),
    ParamSpec("camera_qos", "reliable", "camera subscription QoS: best_effort (a driver that only offers best "
              "effort), anything else reliable (cell_sim; best effort drops fragments of large depth images under load)"),
)


class _Frame:
    def __init__(self) -> None:
        self.rgb: np.ndarray | None = None
        self.depth: np.ndarray | None = None
        self.seg: np.ndarray | None = None
        self.K: np.ndarray | None = None
        self.depth_time = 0.0  # monotonic receive time
        self.depth_stamp = 0.0  # header stamp (s): when the image was taken


class ScenePerceptionNode(M2SNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("scene_perception", **kwargs)
        p = self.declare_params(PARAMS)
        self.frame_timeout = p["frame_timeout_s"]
        self.oracle = p["oracle"]
        self.T_world_optical = self.cell.camera.pose_world()
        self.guard = PathGuard.from_params(self.params)  # mesh paths of /perception/detect: under the read roots
        # the table is the workspace; the arm bases (static, from the config) are not part candidates
        self.identifier = Identifier(segment_params=params_for_cell(self.cell))
        self.bodies: list[dict[str, Any]] | None = None
        self.prior: dict[str, np.ndarray] = {}
        self.frame = _Frame()
        self._frame_lock = threading.Lock()
        self._new_frame = threading.Condition(self._frame_lock)
        self._detect_lock = threading.Lock()  # one capture at a time (2 cores)
        qos = QOS_SENSOR if p["camera_qos"] == "best_effort" else QOS_CAMERA
        self.create_subscription(Image, "/camera/color/image_raw", self._on_color, qos, callback_group=self.cb_group)
        self.create_subscription(Image, "/camera/depth/image_raw", self._on_depth, qos, callback_group=self.cb_group)
        self.create_subscription(CameraInfo, "/camera/color/camera_info", self._on_info, qos,
                                 callback_group=self.cb_group)
        if self.oracle:
            self.get_logger().warning("ORACLE mode: candidates from /sim/camera/segmentation (evaluation only)")
            self.create_subscription(Image, "/sim/camera/segmentation", self._on_seg, qos,
                                     callback_group=self.cb_group)
        self.pub_parts = self.json_publisher("/scene/parts", "scene_parts", latched=True)
        self.pub_poses = self.create_publisher(PoseArray, "/scene/part_poses", QOS_LATCHED)
        self.pub_image = self.create_publisher(Image, "/scene/labeled_image", QOS_LATCHED)
        self.json_service("/perception/detect", "detect_request", self.on_detect, response_schema="scene_parts")
        self.json_service("/perception/locate", "locate_request", self.on_locate, response_schema="locate_result")
        self.json_service("/perception/compare", "compare_request", self.on_compare, response_schema="compare_result")
        self.create_service(Trigger, "/perception/capture", self.on_capture, callback_group=self.cb_group)

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        if "frame_timeout_s" in changes:  # read by each capture
            self.frame_timeout = float(changes["frame_timeout_s"])

    # -- camera ---------------------------------------------------------------------------------------------
    def _decode(self, msg: Image) -> np.ndarray | None:
        try:
            return imaging.decode(msg.encoding, msg.height, msg.width, msg.step, msg.data, bool(msg.is_bigendian))
        except imaging.ImageFormatError as e:
            self.get_logger().warning(f"dropped image: {e}", throttle_duration_sec=5.0)
            return None

    def _on_color(self, msg: Image) -> None:
        arr = self._decode(msg)
        if arr is None:
            return
        try:
            rgb = imaging.to_rgb(msg.encoding, arr)
        except imaging.ImageFormatError as e:
            self.get_logger().warning(str(e), throttle_duration_sec=5.0)
            return
        with self._frame_lock:
            self.frame.rgb = rgb

    def _on_depth(self, msg: Image) -> None:
        arr = self._decode(msg)
        if arr is None:
            return
        try:
            depth = imaging.to_metres(msg.encoding, arr)
        except imaging.ImageFormatError as e:
            self.get_logger().warning(str(e), throttle_duration_sec=5.0)
            return
        with self._new_frame:
            self.frame.depth = depth
            self.frame.depth_time = time.monotonic()
            self.frame.depth_stamp = Time.from_msg(msg.header.stamp).nanoseconds * 1e-9
            self._new_frame.notify_all()

    def _on_seg(self, msg: Image) -> None:
        arr = self._decode(msg)
        if arr is not None:
            with self._frame_lock:
                self.frame.seg = arr.astype(np.int32)

    def _on_info(self, msg: CameraInfo) -> None:
        K = np.asarray(msg.k, float).reshape(3, 3)
        if K[0, 0] > 0 and K[1, 1] > 0:
            with self._frame_lock:
                self.frame.K = K

    def _fresh_frame(self, after: float) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None]:
        """(depth, rgb, K, segmentation) from a depth image received after `after` (monotonic) and taken after now
        by its stamp: a frame rendered (or exposed) before a motion ended can arrive after it, showing a lifted
        part where it was on the way up. A camera that leaves stamps at zero is judged by receive time alone."""
        deadline = after + self.frame_timeout
        taken_after = self.get_clock().now().nanoseconds * 1e-9
        with self._new_frame:
            while self.frame.depth is None or self.frame.depth_time < after or (
                    0.0 < self.frame.depth_stamp < taken_after):
                left = deadline - time.monotonic()
                if left <= 0:
                    what = "no depth image yet" if self.frame.depth is None else "no new depth image"
                    newest = ""
                    if self.frame.depth is not None:  # says whether frames stopped, or came stamped too early
                        newest = (f" (the newest received {time.monotonic() - self.frame.depth_time:.1f} s ago, "
                                  f"stamped {taken_after - self.frame.depth_stamp:.1f} s before the request)")
                    raise JsonServiceError("no_camera", f"{what} on /camera/depth/image_raw within "
                                                        f"{self.frame_timeout:.1f} s{newest}")
                self._new_frame.wait(timeout=left)
            f = self.frame
            K = f.K if f.K is not None else self.cell.camera.K
            return f.depth.copy(), None if f.rgb is None else f.rgb.copy(), K.copy(), \
                None if f.seg is None else f.seg.copy()

    # -- services -------------------------------------------------------------------------------------------
    def _check_bodies(self, bodies: list[dict[str, Any]]) -> None:
        """Ids, mesh poses and mesh files of a request, before anything is kept. A mesh that does not exist stays
        the identifier's business (that body is reported missing, "not found"); one outside the read roots, not a
        regular file or too large refuses the request."""
        if len(bodies) > MAX_BODIES:
            raise InvalidInput(f"{len(bodies)} bodies (limit {MAX_BODIES})", "too_large")
        check_ids([b["id"] for b in bodies], "bodies[].id")
        for b in bodies:
            for k, m in enumerate(b["meshes"]):
                where = f"{b['id'][:64]} meshes[{k}]"
                if m.get("pose") is not None:
                    check_pose(m["pose"], f"{where}.pose", max_offset=5.0)
                self.guard.check_read(m["path"], what=f"{where} mesh", missing_ok=True)

    def on_detect(self, req: dict[str, Any]) -> dict[str, Any]:
        self._check_bodies(req["bodies"])
        expected = {b["id"]: check_pose(b["expected"], f"{b['id'][:64]}.expected", max_offset=5.0)
                    for b in req["bodies"] if b.get("expected") is not None}
        bodies = [{k: v for k, v in b.items() if k != "expected"} for b in req["bodies"]]  # models stay cached
        if bodies != self.bodies:
            self.prior = {}  # last poses keep equivalent instances stable only within one job's bodies
        self.bodies = bodies
        return self._capture(time.monotonic(), publish=bool(req.get("publish", True)), expected=expected)

    def on_locate(self, req: dict[str, Any]) -> dict[str, Any]:
        if self.bodies is None or req["body"] not in {b["id"] for b in self.bodies}:
            raise JsonServiceError("unknown_body", f"{req['body'][:64]!r} is not a body of the last /perception/detect")
        prior = check_pose(req["prior"], "prior", max_offset=5.0)
        with self._detect_lock:
            t0 = time.perf_counter()
            self.identifier.set_bodies(self.bodies)
            depth, _rgb, K, _seg = self._fresh_frame(time.monotonic())
            found = self.identifier.locate(depth, K, self.T_world_optical, req["body"], prior,
                                           float(req.get("max_shift_m", 0.03)))
        self.get_logger().info(f"locate {req['body']}: {found.to_json()}")
        return {"schema": "locate_result", "body": req["body"], **found.to_json(),
                "seconds": round(time.perf_counter() - t0, 3)}

    def on_compare(self, req: dict[str, Any]) -> dict[str, Any]:
        if self.bodies is None or req["body"] not in {b["id"] for b in self.bodies}:
            raise JsonServiceError("unknown_body", f"{req['body'][:64]!r} is not a body of the last /perception/detect")
        poses = [check_pose(x, f"poses[{i}]", max_offset=5.0) for i, x in enumerate(req["poses"])]
        with self._detect_lock:
            t0 = time.perf_counter()
            self.identifier.set_bodies(self.bodies)
            depth, _rgb, K, _seg = self._fresh_frame(time.monotonic())
            scores = self.identifier.compare(depth, K, self.T_world_optical, req["body"], poses)
        return {"schema": "compare_result", "body": req["body"], "scores": scores,
                "seconds": round(time.perf_counter() - t0, 3)}

    def on_capture(self, _req: Trigger.Request, res: Trigger.Response) -> Trigger.Response:
        if self.bodies is None:
            res.success, res.message = False, "no bodies known yet: call /perception/detect first"
            return res
        try:
            reply = self._capture(time.monotonic(), publish=True)
            res.success, res.message = True, dumps(reply)
        except JsonServiceError as e:
            res.success, res.message = False, dumps(e.to_json())
        except Exception as e:  # noqa: BLE001 - answer, log, keep running
            self.get_logger().error(f"capture failed: {type(e).__name__}: {e}")
            res.success, res.message = False, dumps({"ok": False, "error": {"code": "internal", "message": str(e)}})
        return res

    def _capture(self, after: float, publish: bool, expected: dict[str, np.ndarray] | None = None
                 ) -> dict[str, Any]:
        with self._detect_lock:
            assert self.bodies is not None
            self.identifier.set_bodies(self.bodies)
            depth, rgb, K, seg = self._fresh_frame(after)
            if self.oracle and seg is None:
                raise JsonServiceError("no_segmentation", "ORACLE mode but no /sim/camera/segmentation received")
            result = self.identifier.detect(depth, K, self.T_world_optical, prior=self.prior,
                                            segmentation=seg if self.oracle else None, expected=expected)
            self.prior.update({d.body.id: d.T_world_body for d in result.detections if d.body is not None})
            payload = {"schema": "scene_parts", "stamp": time.time(), **result.to_json()}
            if publish:
                self._publish(payload, result, rgb, depth)
            self.get_logger().info(
                f"capture: {len(result.detections)} parts, {len(result.unknown)} unknown, "
                f"{len(result.missing)} missing, {result.seconds:.2f} s")
            return payload

    def _publish(self, payload: dict[str, Any], result: SceneResult, rgb: np.ndarray | None,
                 depth: np.ndarray) -> None:
        self.pub_parts.publish({k: v for k, v in payload.items() if k != "schema"})
        stamp = self.get_clock().now().to_msg()
        poses = PoseArray()
        poses.header.stamp, poses.header.frame_id = stamp, "world"
        for d in result.detections:
            p, q = pose_to_pq(d.T_world_body)
            pose = Pose()
            pose.position.x, pose.position.y, pose.position.z = (float(v) for v in p)
            pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (float(v) for v in q)
            poses.poses.append(pose)
        self.pub_poses.publish(poses)
        if rgb is None or rgb.shape[:2] != depth.shape:
            # no colour (or another size): mark a grey rendering of the depth image instead
            g = np.clip(255 * (1.0 - (depth - 0.5) / 1.5), 0, 255).astype(np.uint8)
            g[depth <= 0] = 0
            rgb = np.repeat(g[:, :, None], 3, axis=2)
        img = labeled_image(rgb, result.masks())
        msg = Image()
        msg.header.stamp, msg.header.frame_id = stamp, "camera_color_optical_frame"
        msg.height, msg.width = img.shape[:2]
        msg.encoding, msg.is_bigendian, msg.step = "rgb8", 0, img.shape[1] * 3
        msg.data = img.tobytes()
        self.pub_image.publish(msg)

    def health(self) -> tuple[bool, str]:
        with self._frame_lock:
            seen = self.frame.depth is not None
        return True, "ready" + ("" if seen else " (no depth image received yet)") + \
            (" [ORACLE segmentation mode]" if self.oracle else "")


def main(args: list[str] | None = None) -> int:
    return run_node(ScenePerceptionNode, args)


if __name__ == "__main__":
    sys.exit(main())
