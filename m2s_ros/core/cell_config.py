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
    clear: np.ndarray | None = None  # joints turned away from the table, out of the camera's view; None: none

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


# rad a trajectory point may lie past a joint limit: round-off of the planner's splines. The planner checks its
# trajectories with it and the driver accepts them with it (one number: a planned point at -3.9270001 of -3.927 was
# refused by a driver stricter than the planner)
POSITION_LIMIT_TOL = 1e-6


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
class RackConfig:
    """A staging rack for boards (the paper's fixture): a base plate with pairs of fins; each pair holds one board
    standing on its long edge, so an arm takes it from above along its thin top edge."""

    name: str
    centre: np.ndarray  # (x, y) of the plate's centre on the table top
    yaw: float  # rad; slots run along the rack's x axis
    length: float  # m, along the slots
    plate: float  # m, plate thickness (boards stand on it)
    slot_widths: tuple[float, ...]  # m, gap between the two fins of each slot
    pitch: float  # m, slot centre to slot centre (room for the open gripper's fingers between boards)
    fin_thickness: float
    fin_height: float  # m, above the plate
    margin: float  # m, plate beyond the outer fins
    stop: float = 0.0  # an end stop at the slots' +x end (1), -x end (-1), or none (0): boards stand against it
    stop_thickness: float = 0.008

    def stop_x(self) -> float | None:
        """x (rack and slot frame) of the end stop's inner face, where a board's end rests; None without a stop."""
        if not self.stop:
            return None
        return float(np.sign(self.stop)) * (self.length / 2 - self.stop_thickness)

    @property
    def depth(self) -> float:
        return (len(self.slot_widths) - 1) * self.pitch + self.slot_widths[-1] / 2 + self.slot_widths[0] / 2 \
            + 2 * self.fin_thickness + 2 * self.margin

    def T_world_rack(self) -> np.ndarray:
        """The rack frame: plate centre on the table top (z = 0), x along the slots."""
        return pose_from_rpy([float(self.centre[0]), float(self.centre[1]), 0.0], [0.0, 0.0, float(self.yaw)])

    def slot_offsets(self) -> list[float]:
        """y of each slot's centre line in the rack frame, front (most negative) first."""
        n = len(self.slot_widths)
        return [(k - (n - 1) / 2) * self.pitch for k in range(n)]

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(T_world_box centre, full extents) of every solid piece: the plate, then two fins per slot."""
        T = self.T_world_rack()
        out = [(T @ _translation(0.0, 0.0, self.plate / 2), np.array([self.length, self.depth, self.plate]))]
        for y, w in zip(self.slot_offsets(), self.slot_widths):
            for side in (-1.0, 1.0):
                yc = y + side * (w / 2 + self.fin_thickness / 2)
                out.append((T @ _translation(0.0, yc, self.plate + self.fin_height / 2),
                            np.array([self.length, self.fin_thickness, self.fin_height])))
        if self.stop:  # across all slots, as high as the fins
            x = float(np.sign(self.stop)) * (self.length / 2 - self.stop_thickness / 2)
            out.append((T @ _translation(x, 0.0, self.plate + self.fin_height / 2),
                        np.array([self.stop_thickness, self.depth, self.fin_height])))
        return out

    @staticmethod
    def from_params(name: str, d: dict[str, Any]) -> "RackConfig":
        r = RackConfig(name=name, centre=np.asarray(d["centre"], float)[:2], yaw=float(d.get("yaw", 0.0)),
                       length=float(d["length"]), plate=float(d.get("plate", 0.01)),
                       slot_widths=tuple(float(w) for w in d["slot_widths"]), pitch=float(d["pitch"]),
                       fin_thickness=float(d.get("fin_thickness", 0.008)), fin_height=float(d.get("fin_height", 0.04)),
                       margin=float(d.get("margin", 0.01)), stop=float(d.get("stop", 0.0)),
                       stop_thickness=float(d.get("stop_thickness", 0.008)))
        if not r.slot_widths or r.pitch < max(r.slot_widths) + r.fin_thickness:
            raise ValueError(f"rack {name}: slots overlap (pitch {r.pitch} m)")
        return r


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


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
    # where loose parts are laid out: (xmin, ymin, xmax, ymax) on the table top; None = the table less 5 cm
    loose_area: np.ndarray | None = None
    racks: tuple[RackConfig, ...] = ()  # staging racks for boards (static, part of the cell like the table)
    # a parts area beside the table, top flush with it: (centre x, y, size x, y, thickness); None = none
    parts_table: np.ndarray | None = None

    def fixture_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every static piece beyond the table as (T_world_box centre, full extents): the parts table, then the
        racks. The simulator builds them, the planner collides with them, perception removes them."""
        out = []
        if self.parts_table is not None:
            cx, cy, sx, sy, th = (float(v) for v in self.parts_table)
            out.append((_translation(cx, cy, -th / 2), np.array([sx, sy, th])))
        return out + [b for r in self.racks for b in r.boxes()]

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
                arms[name] = ArmConfig(name, pose_from_rpy(a["base_xyz"], a["base_rpy"]), np.asarray(a["home"], float),
                                       np.asarray(a["clear"], float) if a.get("clear") is not None and len(a["clear"])
                                       else None)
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
                loose_area=(np.asarray(c["layout"]["loose_area"], float).reshape(4)
                            if c.get("layout", {}).get("loose_area") is not None else None),
                racks=tuple(RackConfig.from_params(n, d) for n, d in (c.get("fixtures") or {}).items()),
                parts_table=(np.array([*c["parts_table"]["centre"][:2], *c["parts_table"]["size"][:3]], float)
                             if c.get("parts_table") else None),
            )
        except KeyError as e:
            raise ValueError(f"cell config is missing key {e}") from e
