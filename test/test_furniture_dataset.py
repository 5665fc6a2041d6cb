"""Per-step pose dataset: contract fields, target poses that land on the drawn lines, interchangeable equivalents,
round trip through shards, the torch Dataset and collate, and the command line."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from m2s_ros.core.furniture import dataset_cli
from m2s_ros.core.furniture.dataset import (DatasetConfig, PoseStepDataset, collate_steps, generate_dataset,
                                            item_samples, part_samples, random_division)
from m2s_ros.core.furniture.generator import generate_item
from m2s_ros.core.furniture.render import Camera, rasterize
from m2s_ros.core.geometry import invert, transform_points

CFG = DatasetConfig(families=["chair", "stool"], items=10, seed=3, image_size=96, points=128, divisions=3,
                    cameras=2, test_fraction=0.2, shard_size=25)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("pose_ds")
    summary = generate_dataset(CFG, out, progress=False)
    assert summary["samples"]["train"] > 0 and summary["samples"]["test"] > 0
    return out


def _item_of(item_id: str):
    fam, seed = item_id.rsplit("_", 1)
    return generate_item(fam, int(seed))


def test_fields_follow_the_contract(root) -> None:
    ds = PoseStepDataset(root, "train")
    s = ds[0]
    C = s["points"].shape[0]
    assert s["image"].dtype == torch.uint8 and s["image"].shape == (96, 96)
    assert s["points"].dtype == torch.float32 and s["points"].shape == (C, 128, 3)
    assert s["T_cam_canon"].shape == (C, 4, 4) and s["T_cam_canon"].dtype == torch.float32
    assert s["T_mesh_canon"].shape == (C, 4, 4) and s["T_mesh_canon"].dtype == torch.float32
    assert s["equiv"].dtype == torch.int64 and s["equiv"].shape == (C,)
    assert isinstance(s["family"], str) and isinstance(s["item_id"], str)
    assert 2 <= C <= CFG.max_components
    # canonical clouds: centred, PCA-aligned (variance decreasing along x, y, z)
    p = s["points"].numpy().astype(float)
    assert np.abs(p.mean(1)).max() < 1e-5
    var = p.var(1)
    assert (var[:, 0] >= var[:, 1] - 1e-9).all() and (var[:, 1] >= var[:, 2] - 1e-9).all()


def test_split_by_item(root) -> None:
    tr, te = PoseStepDataset(root, "train"), PoseStepDataset(root, "test")
    a = {tr[i]["item_id"] for i in range(len(tr))}
    b = {te[i]["item_id"] for i in range(len(te))}
    assert a and b and not (a & b)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["samples"]["train"] == len(tr) and meta["samples"]["test"] == len(te)


def test_round_trip_matches_direct_generation(root) -> None:
    from m2s_ros.core.furniture.dataset import _item_plan, _generate_one

    plan = _item_plan(CFG)
    f, j, seed, split = next(p for p in plan if p[3] == "train")
    _, direct = _generate_one((CFG, f, j, seed, split))
    ds = PoseStepDataset(root, "train")
    for k in range(len(direct)):
        got = ds.sample_numpy(k)
        want = direct[k]
        assert got["item_id"] == want["item_id"] == f"{f}_{seed:05d}"
        assert np.array_equal(got["image"], want["image"])
        for key in ("points", "T_cam_canon", "T_mesh_canon", "equiv"):
            assert np.array_equal(got[key], want[key]), key
        assert ds.scale(k) == pytest.approx(float(want["scale"]))


def test_components_with_target_poses_land_on_the_drawn_lines(root) -> None:
    ds = PoseStepDataset(root, "train")
    S = ds.image_size
    for i in range(0, len(ds), max(1, len(ds) // 6)):
        s = ds.sample_numpy(i)
        img = s["image"]
        # outside = the white region connected to the border
        ff = (img == 255).astype(np.uint8)
        mask = np.zeros((S + 2, S + 2), np.uint8)
        cv2.floodFill(ff, mask, (0, 0), 2)
        # (a point on a silhouette may round to the next pixel out: allow one pixel)
        outside = cv2.erode((ff == 2).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        dist = cv2.distanceTransform((img > 0).astype(np.uint8), cv2.DIST_L2, 3)
        item = _item_of(s["item_id"])
        cams = []
        for c in range(len(s["points"])):
            T_cc = s["T_cam_canon"][c].astype(float)
            cams.append(T_cc @ invert(s["T_mesh_canon"][c].astype(float)))  # T_cam_mesh, one per step
            pc = transform_points(T_cc, s["points"][c])
            uv = pc[:, :2] * ds.scale(i) + S / 2
            ij = np.clip(uv.astype(int), 0, S - 1)
            assert (~outside[ij[:, 1], ij[:, 0]]).mean() > 0.99, "cloud falls inside the drawing"
        for T in cams[1:]:
            assert np.allclose(T, cams[0], atol=1e-4), "all components share one camera"
        comps = ds.component_parts(i)
        parts = sorted(p for c in comps for p in c)
        for c, cp in enumerate(comps):  # each cloud really is sampled from its component's parts
            mesh_pts = transform_points(s["T_mesh_canon"][c].astype(float), s["points"][c])
            near = cKDTree(np.concatenate([item.meshes[p].vertices for p in cp]))
            assert near.query(mesh_pts)[0].max() < max(max(item.meshes[p].extents) for p in cp)
        cam = Camera(cams[0], size=S, scale=ds.scale(i))
        buf = rasterize([item.meshes[p] for p in parts], cam, part_ids=parts)
        V = np.concatenate([item.meshes[p].vertices for p in parts])
        pid = np.concatenate([np.full(len(item.meshes[p].vertices), p) for p in parts])
        uv, z = cam.project_world(V)
        ij = np.clip(np.floor(uv).astype(int), 0, S - 1)
        # visible: the vertex's own part is drawn at its pixel, at its depth (within two pixels' worth)
        visible = (buf.part[ij[:, 1], ij[:, 0]] == pid) & (np.abs(buf.depth[ij[:, 1], ij[:, 0]] - z) < 2 / ds.scale(i))
        assert visible.sum() >= 4
        on = dist[ij[visible, 1], ij[visible, 0]] <= 1.5
        assert on.mean() > 0.9, (on.mean(), i, s["item_id"])
        uv2 = uv + 0.08 * S  # the same with a wrong pose: it misses
        ij2 = np.clip(np.floor(uv2).astype(int), 0, S - 1)
        assert (dist[ij2[visible, 1], ij2[visible, 0]] <= 1.5).mean() < on.mean() - 0.25


def test_equivalent_components_are_interchangeable(root) -> None:
    ds = PoseStepDataset(root, "train")
    pairs = 0
    for i in range(len(ds)):
        s = ds.sample_numpy(i)
        eq = s["equiv"]
        for a in range(len(eq)):
            for b in range(a + 1, len(eq)):
                if eq[a] == eq[b]:
                    d = cKDTree(s["points"][a]).query(s["points"][b])[0].max()
                    assert d < 1e-4
                    pairs += 1
    assert pairs > 0


def test_part_samples_are_rigid_images_for_equivalent_parts() -> None:
    it = generate_item("table", 4)
    sm = part_samples(it, 64, seed=0)
    for g in it.equivalence_groups():
        for j in g[1:]:
            A, B = sm[g[0]], sm[j]
            # same pairwise distances = same cloud up to a rigid motion, point for point
            da = np.linalg.norm(A[:, None] - A[None], axis=-1)
            db = np.linalg.norm(B[:, None] - B[None], axis=-1)
            assert np.abs(da - db).max() < 1e-9


def test_divisions_are_connected_components() -> None:
    import networkx as nx

    it = generate_item("bench", 1)
    g = it.contact_graph()
    rng = np.random.default_rng(0)
    for _ in range(30):
        comps = random_division(rng, g, max_components=4)
        assert 2 <= len(comps) <= 4
        flat = [p for c in comps for p in c]
        assert len(flat) == len(set(flat))
        assert nx.is_connected(g.subgraph(flat))
        assert all(nx.is_connected(g.subgraph(c)) for c in comps)


def test_collate_pads_with_a_mask(root) -> None:
    ds = PoseStepDataset(root, "train")
    idx = sorted(range(len(ds)), key=lambda i: len(ds[i]["points"]))
    batch = [ds[idx[0]], ds[idx[-1]], ds[idx[len(idx) // 2]]]
    out = collate_steps(batch)
    C = max(len(b["points"]) for b in batch)
    assert out["points"].shape == (3, C, 128, 3) and out["image"].shape == (3, 96, 96)
    assert out["mask"].dtype == torch.bool and out["mask"].shape == (3, C)
    assert out["mask"].sum(1).tolist() == [len(b["points"]) for b in batch]
    pad = ~out["mask"]
    if pad.any():
        assert (out["equiv"][pad] == -1).all()
        assert torch.allclose(out["T_cam_canon"][pad], torch.eye(4).expand(int(pad.sum()), 4, 4))
    # numpy inputs work too
    assert collate_steps([ds.sample_numpy(0)])["points"].shape[1] == len(ds[0]["points"])


def test_item_samples_deterministic() -> None:
    it = generate_item("stool", 2)
    a = item_samples(it, CFG, np.random.default_rng(1))
    b = item_samples(it, CFG, np.random.default_rng(1))
    assert len(a) == len(b) > 0
    assert all(np.array_equal(x["image"], y["image"]) and np.array_equal(x["T_cam_canon"], y["T_cam_canon"])
               for x, y in zip(a, b))


def test_cli_generate_and_sheet(tmp_path, capsys) -> None:
    rc = dataset_cli.main(["generate", "--families", "box", "--items", "2", "--seed", "1", "--out",
                           str(tmp_path / "ds"), "--image-size", "64", "--points", "64", "--divisions", "2",
                           "--cameras", "1", "--no-progress", "--json"])
    assert rc == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["ok"] and last["samples"]["train"] + last["samples"]["test"] == 4 and last["samples_per_second"] > 0
    rc = dataset_cli.main(["sheet", "--out", str(tmp_path / "s.png"), "--size", "64", "--json"])
    assert rc == 0 and (tmp_path / "s.png").exists()
    rc = dataset_cli.main(["item", "--demo-stool", "--out", str(tmp_path / "stool"), "--json"])
    assert rc == 0 and (tmp_path / "stool" / "item.json").exists()
    rc = dataset_cli.main(["manual", "--item", str(tmp_path / "stool"), "--out", str(tmp_path / "man"), "--json"])
    assert rc == 0 and (tmp_path / "man" / "step_2.png").exists()
    assert dataset_cli.main(["manual", "--item", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 1
