"""A job: which furniture, which manual, which planner and pose source, which layout (a ROS 2 params YAML).

The one reader of job files: the executive runs a `Job`, and the manual planner plans a job's graph from the same
fields (`plan_request`: its planner and its `vlm:` section).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from m2s_ros.core.cell_config import REPO_ROOT

PLANNERS = ("annotated", "recorded", "openai")
# noisy: ground truth moved 50 mm and turned 20 deg per part (seeded): the check that wrong poses never count
POSE_SOURCES = ("model", "ground_truth", "noisy")
PERCEPTION = ("registration", "oracle")
# the `vlm:` keys a plan request takes (msg_schemas/plan_request.json): an OpenAI-compatible model, when configured
VLM_REQUEST_KEYS = ("model", "base_url", "max_attempts", "samples")


@dataclass(frozen=True)
class Job:
    name: str
    item: str  # "generated:<family>:<seed>", "generated:demo_stool", an item folder, or "ikea:Category/name"
    manual: str = "render"  # "render" (our line drawings) or a folder of step_<k>.png
    planner: str = "annotated"
    pose_source: str = "model"
    perception: str = "registration"
    layout_seed: int = 0
    arms: tuple[str, ...] = ("left_arm", "right_arm")
    position_tolerance: float = 0.03  # m: a placed component this close to its target is fastened (sim)
    angle_tolerance: float = 0.3  # rad
    # the world's capture range (sim): a part this close to a design-consistent pose is pulled in and fastened
    capture_position: float = 0.01  # m, at the part's centre
    capture_angle: float = 0.0872664626  # rad (5 deg)
    min_pose_confidence: float = 0.5  # a step whose estimated poses explain less of the drawing is refused
    vlm: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    @staticmethod
    def from_dict(d: dict[str, Any], source: str = "", default_name: str | None = None) -> "Job":
        """A job from its mapping; `default_name`: the name of a job that gives none (else a name is required)."""
        if "name" not in d and default_name is not None:
            d = {**d, "name": default_name}
        if "name" not in d or "item" not in d:
            raise ValueError(f"job {source or ''} needs 'name' and 'item'")
        job = Job(
            name=str(d["name"]), item=str(d["item"]), manual=str(d.get("manual", "render")),
            planner=str(d.get("planner", "annotated")), pose_source=str(d.get("pose_source", "model")),
            perception=str(d.get("perception", "registration")), layout_seed=int(d.get("layout_seed", 0)),
            arms=tuple(d.get("arms", ("left_arm", "right_arm"))),
            position_tolerance=float(d.get("position_tolerance", 0.03)),
            angle_tolerance=float(d.get("angle_tolerance", 0.3)),
            capture_position=float(d.get("capture_position", 0.01)),
            capture_angle=float(d.get("capture_angle", 0.0872664626)),
            min_pose_confidence=float(d.get("min_pose_confidence", 0.5)),
            vlm=dict(d.get("vlm", {}) or {}), source=source,
        )
        for value, allowed, what in ((job.planner, PLANNERS, "planner"), (job.pose_source, POSE_SOURCES, "pose_source"),
                                     (job.perception, PERCEPTION, "perception")):
            if value not in allowed:
                raise ValueError(f"job {job.name}: {what} {value!r} not one of {allowed}")
        if not (0 < job.capture_position <= 0.5 and 0 < job.capture_angle <= 3.1416):
            raise ValueError(f"job {job.name}: capture range {job.capture_position} m / {job.capture_angle} rad "
                             "must be positive (at most 0.5 m / pi)")
        if not 0.0 <= job.min_pose_confidence <= 1.0:  # NaN fails too
            raise ValueError(f"job {job.name}: min_pose_confidence {job.min_pose_confidence} must be in [0, 1]")
        return job

    @staticmethod
    def load(path: str | Path, need_name: bool = True) -> "Job":
        """From a job YAML: `assembly_executive: ros__parameters: job: {...}` (or a bare `job:` mapping). Without
        `need_name`, a job that gives no name is named after its file (the planner needs only what to plan)."""
        path = resolve_job_path(path)
        data = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: not a job file (top level must be a mapping)")
        if "assembly_executive" in data:
            data = (data["assembly_executive"] or {}).get("ros__parameters", {}) or {}
        if "job" not in data or not isinstance(data["job"], dict):
            raise ValueError(f"{path}: no 'job' mapping")
        return Job.from_dict(data["job"], source=str(path), default_name=None if need_name else path.stem)

    def key(self) -> str:
        """What the job asks for, as a short hash: a failed run is continued only by the same job."""
        import dataclasses
        import hashlib
        import json

        fields = {k: v for k, v in dataclasses.asdict(self).items() if k != "source"}
        return hashlib.sha1(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def plan_request(self) -> dict[str, Any]:
        """What `/manual_planner/plan` needs from this job beyond the item: its planner backend and the `vlm:`
        settings it names."""
        return {"backend": self.planner, **{k: self.vlm[k] for k in VLM_REQUEST_KEYS if k in self.vlm}}


def resolve_job_path(path: str | Path) -> Path:
    """A job path as given, or relative to the repo, or a bare name under config/jobs/."""
    p = Path(path)
    for cand in (p, REPO_ROOT / p, REPO_ROOT / "config" / "jobs" / f"{p}.yaml", REPO_ROOT / "config" / "jobs" / p):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"job file {path} not found")
