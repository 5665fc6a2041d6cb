"""The cell's description (table, arms, camera, limits) loaded from the ROS 2 params YAML.

Nodes and ROS-free tools read the same file, so the planner's arm bases and the simulator's cannot disagree.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from m2s_ros.core.geometry import pose_from_rpy

REPO_ROOT = Path(__file__).resolve().parents[2]


def default_config_path() -> Path:
    """config/cell.yaml of the source tree, or of the installed share folder."""
    candidates = [REPO_ROOT / "config" / "cell.yaml"]
    try:  # installed with colcon/ament
        from ament_index_python.packages import get_package_share_directory  # type: ignore

        candidates.append(Path(get_package_share_directory("m2s_ros")) / "config" / "cell.yaml")
    except Exception:  # noqa: BLE001 - ament index is optional
        pass
    for c in candidates:
        if c.exists():
            return c
    raise FileNotFoundError("config/cell.yaml not found; pass --config")


def load_params(path: str | Path | None = None, node: str | None = None) -> dict[str, Any]:
    """Parameters of `node` from a params YAML: the `/**` section merged with the node's own (node wins)."""
    path = Path(path) if path else default_config_path()
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a ROS 2 params file (top level must be a mapping)")
    merged: dict[str, Any] = {}
    for key in ("/**", node):
        if key and key in data:
            section = data[key]
            if not isinstance(section, dict) or "ros__parameters" not in section:
                raise ValueError(f"{path}: section {key!r} lacks ros__parameters")
            _deep_merge(merged, section["ros__parameters"] or {})
    return merged


def _deep_merge(dst: dict, src: dict) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _deep_merge(dst[k], v)
        else:
            dst[k] = v


@dataclass(frozen=True)
class ArmConfig:
    name: str
    base: np.ndarray  # T_world_base
    home: np.ndarray

    @property
    def joint_names(self) -> list[str]:
        prefix = self.name.split("_")[0]
        return [f"{prefix}_joint{i}" for i in range(1, 7)]


@dataclass(frozen=True)
class CameraConfig:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float
    far: float
    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray
    rate_hz: float
    depth_noise: bool

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def pose_world(self) -> np.ndarray:
        """T_world_camera_color_optical_frame (x right, y down, z forward)."""
        z = self.target - self.eye
        z = z / np.linalg.norm(z)
        x = np.cross(z, self.up)
        x = x / np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, self.eye
        return T


@dataclass(frozen=True)
class Limits:
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    gripper_open: float
    gripper_closed: float


@dataclass(frozen=True)
class CellConfig:
    seed: int
    table_size: np.ndarray
    arms: dict[str, ArmConfig]
    tool_offset: float
    camera: CameraConfig
    part_mass: float
    part_friction: float
    limits: Limits
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @staticmethod
    def load(path: str | Path | None = None) -> "CellConfig":
        return CellConfig.from_params(load_params(path))

    @staticmethod
    def from_params(params: dict[str, Any]) -> "CellConfig":
        try:
            c = params["cell"]
            arms = {}
            for name in c["arms"]["names"]:
                a = c["arms"][name]
                arms[name] = ArmConfig(name, pose_from_rpy(a["base_xyz"], a["base_rpy"]), np.asarray(a["home"], float))
            cam = c["camera"]
            lim = c["limits"]
            return CellConfig(
                seed=int(c.get("seed", 0)),
                table_size=np.asarray(c["table"]["size"], float),
                arms=arms,
                tool_offset=float(c["arms"].get("tool_offset", 0.172)),
                camera=CameraConfig(
                    width=int(cam["width"]), height=int(cam["height"]), fx=float(cam["fx"]), fy=float(cam["fy"]),
                    cx=float(cam["cx"]), cy=float(cam["cy"]), near=float(cam["near"]), far=float(cam["far"]),
                    eye=np.asarray(cam["eye"], float), target=np.asarray(cam["target"], float),
                    up=np.asarray(cam["up"], float), rate_hz=float(cam.get("rate_hz", 2.0)),
                    depth_noise=bool(cam.get("depth_noise", True)),
                ),
                part_mass=float(c["parts"]["mass"]),
                part_friction=float(c["parts"]["lateral_friction"]),
                limits=Limits(
                    lower=np.asarray(lim["lower"], float), upper=np.asarray(lim["upper"], float),
                    velocity=np.asarray(lim["velocity"], float), acceleration=np.asarray(lim["acceleration"], float),
                    jerk=np.asarray(lim["jerk"], float), gripper_open=float(lim["gripper_open"]),
                    gripper_closed=float(lim["gripper_closed"]),
                ),
                raw=c,
            )
        except KeyError as e:
            raise ValueError(f"cell config is missing key {e}") from e
