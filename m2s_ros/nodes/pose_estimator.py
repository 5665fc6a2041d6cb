"""Node `pose_estimator`: one manual step's drawing + component clouds -> component poses in the manual camera frame.

Service `/pose_estimator/estimate` (JSON, msg_schemas/pose_estimate_request.json ->
pose_estimate_response.json): {image: {path | png_base64}, components: [{id, points | meshes: [{path, pose?}]}],
equivalence?, step?, frame?} -> {frame, components: [{id, T_cam_canon, T_mesh_canon, T_cam_mesh}]}.
Publishes each answer's T_cam_canon poses, in component order, on `/assembly/step_poses` (PoseArray, frame
`manual_step_<k>`). Bad input (no components, empty or NaN cloud, unreadable image or mesh) -> an error reply.

Parameters: PARAMS below (types, defaults, descriptions; `m2s param describe pose_estimator NAME`); the
`pose_estimator:` section of config/cell.yaml only overrides them. `mesh_points`, `frame` and `threads` may change at
run time; the method and its checkpoint are loaded at start-up. Each reply component carries `confidence` (0..1, how
much of its drawn lines the drawing has) with `ours` and `search`.
"""
from __future__ import annotations

import threading
from typing import Any

import torch
from geometry_msgs.msg import PoseArray

from m2s_ros.core.model.drawing import BUDGET_S, METHODS, make_estimator
from m2s_ros.core.model.inference import DEFAULT_CHECKPOINT, PoseEstimator
from m2s_ros.core.model.service import RequestError, estimate_reply
from m2s_ros.core.paths import PathGuard
from m2s_ros.ros.framework import QOS_DEFAULT, JsonServiceError, M2SNode, ParamSpec, pose_array, run_node

PARAMS = (
    ParamSpec("method", "ours", f"pose method, one of {', '.join(METHODS)}: ours (the network proposes, the drawing "
              "decides), search (the drawing search alone), network (the checkpoint alone)"),
    ParamSpec("checkpoint", "", "the pose network's checkpoint (empty: the shipped m2s_ros/assets/models/pose_ours.pt)"),
    ParamSpec("device", "cpu", "torch device of the pose network; only cpu is used so far (core/model/drawing.py's "
              "make_estimator loads the network on the CPU)"),
    ParamSpec("threads", 1, "torch CPU threads; applies from the next request", range=(1, 64), live=True),
    ParamSpec("mesh_points", 2048, "points sampled on a component given by meshes; applies from the next request",
              range=(16, 100000), live=True),
    ParamSpec("frame", "manual_step", "frame id of a reply when the request names no step or frame; applies from "
              "the next request", live=True),
    ParamSpec("search_budget_s", BUDGET_S, "CPU s of one step's drawing search after which it stops widening (no "
              "second view, no jumps for a runner-up, no restart) and finishes its best arrangement; 0: no budget; "
              "applies from the next request", range=(0.0, 1e5), live=True),
)


class PoseEstimatorNode(M2SNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("pose_estimator", **kwargs)
        p = self.declare_params(PARAMS)
        self.method = p["method"]
        self.checkpoint = p["checkpoint"] or str(DEFAULT_CHECKPOINT)
        self.device = p["device"]
        self.mesh_points = p["mesh_points"]
        self.frame = p["frame"]
        torch.set_num_threads(p["threads"])
        self.estimator = None
        self.load_error = ""
        try:
            if self.method not in METHODS:
                raise ValueError(f"unknown method {self.method!r}; expected one of {METHODS}")
            self.estimator = make_estimator(self.method, self.checkpoint)
            self._set_budget(p["search_budget_s"])
            self.get_logger().info(f"pose method {self.method} (checkpoint {self.checkpoint})")
        except (OSError, ValueError, RuntimeError) as e:
            # stay up and say why: /health reports it, every request is answered with the reason
            self.load_error = f"cannot load pose model {self.checkpoint}: {e}"
            self.get_logger().error(self.load_error)
        self.guard = PathGuard.from_params(self.params)
        self._lock = threading.Lock()  # one inference at a time: torch on 1-2 cores gains nothing from more
        self.poses_pub = self.create_publisher(PoseArray, "/assembly/step_poses", QOS_DEFAULT)
        self.json_service("/pose_estimator/estimate", "pose_estimate_request", self.on_estimate,
                          response_schema="pose_estimate_response")

    def _set_budget(self, seconds: float) -> None:
        if hasattr(self.estimator, "budget_s"):  # the network alone has no search to budget
            self.estimator.budget_s = float(seconds) or None

    def on_parameters_changed(self, changes: dict[str, Any]) -> None:
        # a request reads mesh_points and frame once, when it starts
        if "search_budget_s" in changes:
            self._set_budget(changes["search_budget_s"])
        if "mesh_points" in changes:
            self.mesh_points = int(changes["mesh_points"])
        if "frame" in changes:
            self.frame = str(changes["frame"])
        if "threads" in changes:
            with self._lock:  # not in the middle of an inference
                torch.set_num_threads(int(changes["threads"]))

    def health(self) -> tuple[bool, str]:
        if self.estimator is None:
            return False, self.load_error
        return True, f"ready ({self.method})"

    def on_estimate(self, req: dict[str, Any]) -> dict[str, Any]:
        if self.estimator is None:
            raise JsonServiceError("model_unavailable", self.load_error)
        # files only under the configured roots (a missing one is reported as bad_image / bad_mesh below)
        paths = [(req.get("image") or {}).get("path"),
                 *(m.get("path") for c in req.get("components") or [] for m in c.get("meshes") or [])]
        for path in paths:
            if path:
                self.guard.check_read(path, missing_ok=True)
        try:
            with self._lock:
                reply, poses = estimate_reply(self.estimator, req, self.mesh_points, self.frame)
        except RequestError as e:
            raise JsonServiceError(e.code, e.message) from e
        if req.get("publish", True):
            self._publish(reply["frame"], [p.T_cam_canon for p in poses])
        return reply

    def _publish(self, frame: str, transforms: list) -> None:
        self.poses_pub.publish(pose_array(frame, transforms, self.get_clock().now().to_msg()))


def main(args: list[str] | None = None) -> int:
    return run_node(PoseEstimatorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
