"""Turn a job into files the nodes read: the item folder, the manual's pages and step drawings, the layout."""
from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from m2s_ros.core.assembly.job import Job
from m2s_ros.core.cell_config import REPO_ROOT, CellConfig
from m2s_ros.core.furniture.item import Item, load_item, write_item
from m2s_ros.core.furniture.render import (Camera, fit_camera, render_manual, render_meshes, sample_view,
                                           surface_centroid)
from m2s_ros.core.geometry import pose_from_json, pose_to_json

log = logging.getLogger(__name__)

STEP_IMAGE_SIZE = 576  # the manual drawings' resolution (the paper's); the estimator resizes to its own
LAYOUT_DRAWS = 40  # table layouts drawn for a job before its parts are said not to fit


@dataclass
class PreparedJob:
    job: Job
    item: Item
    item_dir: Path  # item.json + parts/NN.obj (IKEA-Manual layout)
    manual_dir: Path  # cover.png, step_K.png pages, crops/step_K.png drawings
    layout: dict[str, np.ndarray]  # body id "p<k>" -> T_world_mesh on the table
    _collision: dict[int, Path] = field(default_factory=dict, repr=False)

    def mesh_path(self, part: int) -> Path:
        return self.item_dir / "parts" / f"{part:02d}.obj"

    def collision_path(self, part: int) -> Path:
        """The mesh the simulator collides with (its convex decomposition when not convex), kept beside the item."""
        from m2s_ros.core.sim.world import collision_mesh

        if part not in self._collision:
            self._collision[part] = collision_mesh(self.mesh_path(part), self.item_dir / "collision")
        return self._collision[part]


def materialise_item(ref: str, cache: Path) -> tuple[Item, Path]:
    """The item and a folder holding it: generated items are written once into the cache."""
    if ref.startswith("generated:"):
        from m2s_ros.core.furniture import generator

        spec = ref.split(":")[1:]
        if spec == ["demo_stool"]:
            item = generator.demo_stool()
        elif spec == ["demo_stool_stretchers"]:
            item = generator.demo_stool(stretchers=True)
        elif len(spec) == 2:
            item = generator.generate_item(spec[0], int(spec[1]))
        else:
            raise ValueError(f"bad generated item reference {ref!r} (generated:demo_stool or generated:<family>:<seed>)")
        out = cache / item.name
        if not (out / "item.json").exists():
            write_item(item, out)
        return item, out
    item = load_item(ref)
    if item.source and Path(item.source).is_dir() and (Path(item.source) / "item.json").exists():
        return item, Path(item.source)
    out = cache / item.name.replace("/", "_")
    if not (out / "item.json").exists():
        write_item(item, out)
    return item, out


def step_camera(item: Item, parts: list[int], seed: int, size: int = STEP_IMAGE_SIZE) -> Camera:
    """The manual camera of a step drawing: the seeded view, framed as the pose dataset frames its views (an
    evaluation scores against it; the estimator never gets it)."""
    meshes = [item.meshes[p] for p in parts]
    az, el = sample_view(np.random.default_rng(seed))
    return fit_camera(meshes, az, el, item.up, size=size, center=surface_centroid(meshes))


def step_drawing(item: Item, parts: list[int], seed: int, size: int = STEP_IMAGE_SIZE) -> np.ndarray:
    """A manual-style drawing of `parts` in assembled pose, through `step_camera`."""
    return render_meshes([item.meshes[p] for p in parts], step_camera(item, parts, seed, size), part_ids=parts)


def step_images_for_graph(graph: dict, item: Item, manual_dir: Path, seed: int = 0) -> dict[int, Path]:
    """One drawing per graph step: the manual's own crop when a manual step joins the same parts, else drawn."""
    crops = manual_dir / "crops"
    crops.mkdir(parents=True, exist_ok=True)
    manual_steps = {tuple(sorted(p for c in comps for p in c)): k + 1 for k, comps in enumerate(item.tree_steps())}
    out: dict[int, Path] = {}
    for s in graph["steps"]:
        parts = tuple(sorted(int(p) for p in s["parts"]))
        k = manual_steps.get(parts)
        name = f"step_{k}.png" if k is not None else f"graph_step_{s['id']}.png"
        path = crops / name
        if not path.exists():
            cv2.imwrite(str(path), step_drawing(item, list(parts), seed=seed + 1000 * (k or 100 + int(s["id"]))))
        out[int(s["id"])] = path
    return out


def prepare_job(job: Job, cell: CellConfig, cache: Path | None = None) -> PreparedJob:
    """Item folder, manual pages (rendered when the job says `render`) and the seeded table layout."""
    from m2s_ros.core.sim.layout import LAYOUT_VERSION

    cache = cache or (REPO_ROOT / "runs" / "items")
    item, item_dir = materialise_item(job.item, cache)
    if job.manual == "render":
        manual_dir = item_dir / "manual"
        if not (manual_dir / "cover.png").exists():
            render_manual(item, manual_dir, seed=job.layout_seed)
    else:
        manual_dir = Path(job.manual)
        if not manual_dir.is_dir():
            raise FileNotFoundError(f"job {job.name}: manual folder {manual_dir} not found")
    # keyed by what draws it (the cell's config, the layout code's version): a layout cached before the racks got
    # their end stops put the boards where perception no longer expected them
    key = hashlib.sha1(json.dumps([LAYOUT_VERSION, cell.raw], sort_keys=True, default=str).encode()).hexdigest()[:10]
    layout_file = item_dir / f"layout_seed{job.layout_seed}_{key}.json"
    if layout_file.exists():
        layout = {k: pose_from_json(v) for k, v in json.loads(layout_file.read_text()).items()}
    else:
        layout = draw_layout(item, cell, job.layout_seed, job.name)
        layout_file.write_text(json.dumps({k: pose_to_json(v) for k, v in layout.items()}, indent=1))
    return PreparedJob(job, item, item_dir, manual_dir, layout)


def draw_layout(item: Item, cell: CellConfig, seed: int, job_name: str = "") -> dict[str, np.ndarray]:
    """The item's parts laid out on the table for layout `seed`; ValueError when no draw fits."""
    from m2s_ros.core.sim.layout import random_layout

    meshes = {f"p{i}": m for i, m in enumerate(item.meshes)}
    base = f"p{layout_base(item)}"
    # a draw whose parts do not fit on the table is redrawn (seeded, so repeatable; earlier draws unchanged):
    # the stool's four 0.43 m legs, each turned at random, needed up to 14 draws over layout seeds 100-159
    for attempt in range(LAYOUT_DRAWS):
        try:
            return random_layout(meshes, cell, seed=seed + 7919 * attempt, base_part=base)
        except ValueError as e:
            log.info("layout seed %d: %s; drawing again", seed + 7919 * attempt, e)
    raise ValueError(f"job {job_name}: the parts of {item.name} do not fit on the table in {LAYOUT_DRAWS} layouts")


def layout_base(item: Item) -> int:
    """The part laid out as the build's base: the base of the first step, chosen as the executive chooses it (the
    largest component by area). SUNDVIK's largest part is its seat, which joins last; its first step's base is a
    side frame, which then lies on the table, and the chair is built on its side."""
    from m2s_ros.core.assembly.alignment import choose_base

    steps = item.tree_steps()
    if not steps:
        return int(np.argmax([m.area for m in item.meshes]))
    comps = {str(i): c for i, c in enumerate(steps[0])}
    best = choose_base(list(comps), set(), {k: sum(item.meshes[p].area for p in c) for k, c in comps.items()})
    return int(comps[best][0])
