"""Node `manual_planner`: manual + labelled scene -> hierarchical assembly graph.

Service `/manual_planner/plan` (JSON, msg_schemas/plan_request.json) -> msg_schemas/assembly_graph.json.
Publishes the last graph on `/assembly/graph` (JSON, transient-local) and its drawing on `/assembly/graph_image`
(sensor_msgs/Image rgb8, transient-local); the PNG is also written under `output_dir`.

Parameters: PARAMS below (types, defaults, descriptions; `m2s param describe manual_planner NAME`); config/cell.yaml's
`manual_planner:` section only overrides them. The backend settings apply from the next request when set at run
time; the folders are read at start-up. A request's job (`job`: a job YAML, read by core/assembly/job.py as the
executive reads it) gives the item, the backend (`planner`) and its `vlm:` settings; the request's own fields win.
"""
from __future__ import annotations

import base64
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from sensor_msgs.msg import Image as ImageMsg

from m2s_ros.core.assembly.job import Job
from m2s_ros.core.cell_config import REPO_ROOT
from m2s_ros.core.graph.data import ItemRecord, load_item
from m2s_ros.core.graph.planner import (AnnotatedBackend, BackendError, PlannerConfig, PlannerError, ManualPlanner,
                                        failure_json, folder_inputs, ikea_inputs, make_backend)
from m2s_ros.core.graph.set_of_marks import png_bytes, read_png
from m2s_ros.core.paths import PathGuard, PathRefused, datasets_root
from m2s_ros.core.perception import imaging
from m2s_ros.core.validate import redact_secrets
from m2s_ros.ros.framework import QOS_LATCHED, QOS_SENSOR, JsonServiceError, M2SNode, ParamSpec, run_node

# Declared parameters: the defaults live here. An empty string is "not set".
PARAMS = (
    ParamSpec("backend", "annotated", "graph backend when a request names none: annotated (the manual's "
              "annotations, an offline oracle), recorded (recorded VLM replies) or openai (a live VLM)", live=True),
    ParamSpec("model", "", "VLM model name for the openai backend (empty: the backend's default)", live=True),
    ParamSpec("base_url", "", "OpenAI-compatible endpoint for the openai backend (empty: the backend's default)",
              live=True),
    ParamSpec("max_attempts", 3, "tree answers per sample, the first included", range=(1, 10), live=True),
    ParamSpec("samples", 1, "independent plans; more than 1 votes over them", range=(1, 9), live=True),
    ParamSpec("perception_timeout", 5.0, "s to wait for /scene/labeled_image when a request asks for it",
              range=(0.0, 600.0), live=True),
    ParamSpec("datasets", "", "folder of the data sets (IKEA-Manual, recorded replies); relative to the repository "
              "(empty: M2S_DATASETS, else shared/datasets beside the repository)"),
    ParamSpec("recorded", "", "recorded VLM replies folder (empty: manual2skill_gpt4o in the data sets folder)"),
    ParamSpec("output_dir", "runs/manual_planner", "where the graph drawings are written; relative to the "
              "repository"),
)


def _from_root(path: str) -> Path:
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p


def _redacted(payload: dict[str, Any]) -> dict[str, Any]:
    import json

    return json.loads(redact_secrets(json.dumps(payload)))


class ManualPlannerNode(M2SNode):
    def __init__(self) -> None:
        super().__init__("manual_planner")
        p = self.declare_params(PARAMS)
        # Relative paths are relative to the repository root (where the orchestrator runs nodes).
        self.datasets = datasets_root(p["datasets"])
        self.output_dir = _from_root(p["output_dir"])
        # requests name files (item folders, jobs, scene images): read only under the roots (read_roots param,
        # default data/ assets/ config/ runs/ ../shared/datasets, plus this node's datasets, recorded, output_dir)
        self.recorded = str(_from_root(p["recorded"])) if p["recorded"] else None
        self.guard = PathGuard.from_params(
            self.params, extra_read=[self.datasets, *([Path(self.recorded)] if self.recorded else [])],
            extra_write=[self.output_dir])
        self.graph_pub = self.json_publisher("/assembly/graph", "assembly_graph", latched=True)
        self.image_pub = self.create_publisher(ImageMsg, "/assembly/graph_image", QOS_LATCHED)
        self._scene_lock = threading.Lock()
        self._scene: ImageMsg | None = None
        self.create_subscription(ImageMsg, "/scene/labeled_image", self._on_scene, QOS_SENSOR,
                                 callback_group=self.cb_group)
        self._plan_lock = threading.Lock()  # one plan at a time: a VLM call is slow and costs money
        self.json_service("/manual_planner/plan", "plan_request", self.on_plan)

    def _on_scene(self, msg: ImageMsg) -> None:
        with self._scene_lock:
            self._scene = msg

    # -- request handling -----------------------------------------------------------------------------------------
    def _scene_png(self, req: dict[str, Any]) -> bytes | None:
        spec = req.get("scene_image") or {}
        if isinstance(spec, str):  # a bare path, as the executive sends it
            spec = {"path": spec}
        if "path" in spec:
            try:
                return self.guard.check_read(spec["path"], what="scene image").read_bytes()
            except PathRefused as e:
                code = "bad_request" if e.code == "not_found" else e.code
                raise JsonServiceError(code, f"cannot read scene image: {e}") from e
            except OSError as e:
                raise JsonServiceError("bad_request", f"cannot read scene image: {e}") from e
        if "png_base64" in spec:
            try:
                return base64.b64decode(spec["png_base64"], validate=True)
            except ValueError as e:
                raise JsonServiceError("bad_request", f"scene_image.png_base64 is not base64: {e}") from e
        if spec.get("use_perception"):
            deadline = time.monotonic() + float(self._live("perception_timeout"))
            while time.monotonic() < deadline:
                with self._scene_lock:
                    msg = self._scene
                if msg is not None:
                    try:  # the one decoder: honours the row step and the encoding
                        arr = imaging.to_rgb(msg.encoding, imaging.decode(
                            msg.encoding, msg.height, msg.width, msg.step, bytes(msg.data), bool(msg.is_bigendian)))
                    except imaging.ImageFormatError as e:
                        raise JsonServiceError("bad_request", f"/scene/labeled_image: {e}") from e
                    return png_bytes(np.ascontiguousarray(arr))
                time.sleep(0.05)
            raise JsonServiceError("no_scene", "no /scene/labeled_image received")
        return None

    def _check_paths(self, fields: dict[str, Any]) -> None:
        """Every folder the request names is under a read root (an IKEA-Manual reference is matched against the
        data set's own list, never joined into a path)."""
        item = Path(str(fields["item"]))
        if not item.is_absolute():
            item = REPO_ROOT / item  # where the orchestrator runs the nodes (load_item's working folder)
        if (item / "item.json").exists():
            self.guard.check_read(item / "item.json", what="item")
        if fields.get("dataset"):
            self.guard.check_read_dir(fields["dataset"], what="dataset")
        if fields.get("recorded"):
            self.guard.check_read_dir(fields["recorded"], what="recorded replies folder")

    def _live(self, name: str) -> Any:
        """A declared parameter's value now (a run-time set applies from the next request); "" is None."""
        value = self.get_parameter(name).value
        return None if value == "" else value

    def on_plan(self, req: dict[str, Any]) -> dict[str, Any]:
        fields = dict(req)
        if "job" in req:
            path = self.guard.check_read(req["job"], what="job")
            try:  # the executive's reader: the job's item, planner and `vlm:` settings
                job = Job.load(path, need_name=False)
            except (OSError, yaml.YAMLError, ValueError, UnicodeDecodeError) as e:
                raise JsonServiceError("bad_request", f"cannot read job {req['job']}: {type(e).__name__}: {e}") from e
            fields = {"item": job.item, **job.plan_request(), **{k: v for k, v in req.items() if k != "job"}}
        item = fields.get("item")
        if not item or not isinstance(item, str):
            raise JsonServiceError("bad_request", "the request (or its job) names no item")
        self._check_paths(fields)
        dataset = Path(fields.get("dataset") or self.datasets / "ikea_manual")
        try:
            rec: ItemRecord = load_item(str(item), dataset)
        except (OSError, ValueError, KeyError) as e:
            raise JsonServiceError("unknown_item", str(e)) from e
        kind = fields.get("backend") or self._live("backend")
        try:
            backend = make_backend(kind, root=fields.get("recorded") or self.recorded,
                                   datasets=str(self.datasets),
                                   model=fields.get("model") or self._live("model"),
                                   base_url=fields.get("base_url") or self._live("base_url"))
        except (BackendError, ValueError) as e:
            raise JsonServiceError("backend_unavailable", str(e)) from e
        if isinstance(backend, AnnotatedBackend):
            backend.register(rec)
        cfg = PlannerConfig(max_attempts=int(fields.get("max_attempts", self._live("max_attempts"))),
                            samples=int(fields.get("samples", self._live("samples"))))
        scene = self._scene_png(req)
        with self._plan_lock:
            if rec.source == "ikea_manual":
                inputs = ikea_inputs(rec, with_images=backend.wants_images, dataset_dir=dataset, scene=scene)
            else:
                inputs = folder_inputs(rec, Path(str(item)), with_images=backend.wants_images)
                inputs.scene_image = scene
            try:
                result = ManualPlanner(backend, cfg).plan(inputs)
            except PlannerError as e:
                self.get_logger().warning(redact_secrets(f"plan for {rec.ref} failed: {e}"))
                return _redacted(failure_json(rec.ref, e))
        out = _redacted(result.to_json(rec.ref))  # an endpoint may echo the API key: never in a reply or record
        from m2s_ros.core.graph.graph_png import draw_graph_png  # matplotlib: ~1 s of a restart, only when drawing

        png = draw_graph_png(result.tree, {p["id"]: p["name"] for p in result.parts}, out["equivalence"],
                             title=f"{rec.ref} ({out['provenance']['backend']}"
                                   f"{', oracle' if out['provenance']['oracle'] else ''})")
        try:
            self.output_dir.mkdir(parents=True, exist_ok=True)
            path = self.output_dir / (rec.ref.replace("/", "_") + "_graph.png")
            path.write_bytes(png)
            out["image"] = str(path)
        except OSError as e:
            self.get_logger().warning(f"could not write the graph PNG: {e}")
        if req.get("publish", True):
            self.graph_pub.publish(out)
            self._publish_png(png)
        return out

    def _publish_png(self, png: bytes) -> None:
        rgb = read_png(png)
        msg = ImageMsg()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = "assembly_graph"
        msg.height, msg.width = int(rgb.shape[0]), int(rgb.shape[1])
        msg.encoding = "rgb8"
        msg.step = 3 * msg.width
        msg.data = rgb.tobytes()
        self.image_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    return run_node(ManualPlannerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
