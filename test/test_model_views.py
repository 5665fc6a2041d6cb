"""Training on whole divisions: shared clouds are encoded once, coordinate channels, warm starts, snapshots."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch
import yaml

from m2s_ros.core.model.checkpoint import load_model, save_checkpoint
from m2s_ros.core.model.data import collate, synthetic_samples, to_step_sample
from m2s_ros.core.model.net import ModelConfig, add_coord_channels, build_model
from m2s_ros.core.model.train import init_from_checkpoint, main, view_groups

torch.set_num_threads(1)

TINY = dict(image_size=64, n_points=128, width_mult=0.35, aspp_channels=32, d_model=64, sa1=(32, 8), sa2=(8, 8),
            point_widths1=(32, 32), point_widths2=(64, 64), point_widths3=(64,), n_heads=4, ff_dim=128,
            head_hidden=(64, 32))


def _views(n_divisions: int = 3, n_views: int = 4, seed: int = 0) -> list:
    """Samples as the dataset gives them: each division's clouds (rows) seen from several cameras."""
    base = synthetic_samples(n_divisions, seed, TINY["image_size"], TINY["n_points"], (3,))
    rng = np.random.default_rng(seed)
    out, points, row = [], {}, 0
    for d, s in enumerate(base):
        rows = np.arange(row, row + len(s.equiv))
        row += len(rows)
        clouds = np.concatenate([s.points.numpy(), s.points.numpy()], axis=1)  # more points than the model takes
        for v in range(n_views):
            img = np.full((64, 64), 255, np.uint8)
            img[rng.integers(0, 60):, rng.integers(0, 60)] = 0
            raw = {"image": img, "points": clouds, "T_cam_canon": s.T_cam_canon.numpy(), "equiv": s.equiv.numpy(),
                   "family": "synthetic", "item_id": f"div{d}", "cloud_rows": rows}
            out.append(to_step_sample(raw, TINY["image_size"], TINY["n_points"], 100 * d + v, None, points, 7))
    return out


def test_views_of_a_division_share_their_subsampled_clouds_and_are_grouped():
    samples = _views()
    assert samples[0].points.shape == (3, TINY["n_points"], 3)
    assert torch.equal(samples[0].points, samples[3].points)        # same division, other camera
    assert not torch.equal(samples[0].points, samples[4].points)    # another division
    groups = view_groups(samples)
    assert sorted(map(sorted, groups)) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    # samples without dataset rows stay alone
    assert view_groups(synthetic_samples(3, 0, 64, 128)) == [[0], [1], [2]]


def test_encoding_shared_clouds_once_gives_the_same_poses():
    torch.manual_seed(0)
    model = build_model(ModelConfig(**TINY)).eval()
    b = collate(_views())
    assert len(torch.unique(b["cloud_ids"][b["mask"]])) == 9 and int(b["mask"].sum()) == 36
    once = model(b["image"], b["points"], b["mask"], b["equiv"], b["cloud_ids"])
    each = model(b["image"], b["points"], b["mask"], b["equiv"])
    assert torch.allclose(once["t"], each["t"], atol=1e-5) and torch.allclose(once["R"], each["R"], atol=1e-5)


def test_coordinate_channels():
    x = torch.zeros(2, 1, 4, 6)
    y = add_coord_channels(x)
    assert y.shape == (2, 3, 4, 6)
    assert torch.equal(y[:, 0], x[:, 0])
    assert y[0, 1, 0, 0] == -1 and y[0, 1, 0, -1] == 1 and y[0, 2, 0, 0] == -1 and y[0, 2, -1, 0] == 1
    torch.manual_seed(0)
    model = build_model(ModelConfig(coord_channels=True, **TINY)).eval()
    b = collate(synthetic_samples(2, 1, 64, 128))
    out = model(b["image"], b["points"], b["mask"], b["equiv"])
    assert out["t"].shape == (*b["mask"].shape, 3) and torch.isfinite(out["t"]).all()
    assert model.image_encoder.backbone.features[0][0].in_channels == 3


def test_warm_start_adds_coordinate_channels_without_changing_the_function(tmp_path):
    torch.manual_seed(0)
    old = build_model(ModelConfig(**TINY)).eval()
    save_checkpoint(tmp_path / "old.pt", old)
    torch.manual_seed(1)
    new = build_model(ModelConfig(coord_channels=True, **TINY)).eval()
    b = collate(synthetic_samples(3, 2, 64, 128))
    before = new(b["image"], b["points"], b["mask"], b["equiv"])["t"]
    init_from_checkpoint(new, tmp_path / "old.pt")
    a = old(b["image"], b["points"], b["mask"], b["equiv"])
    n = new(b["image"], b["points"], b["mask"], b["equiv"])
    assert not torch.allclose(before, a["t"], atol=1e-4)
    assert torch.allclose(a["t"], n["t"], atol=1e-5) and torch.allclose(a["R"], n["R"], atol=1e-5)


def test_grouped_training_counts_samples_and_writes_snapshots(tmp_path, capsys):
    cfg = {"name": "g", "seed": 1, "data": {"synthetic": 8, "val_items_fraction": 0.0},
           "model": {"variant": "ours", "coord_channels": True,
                     **{k: list(v) if isinstance(v, tuple) else v for k, v in TINY.items()}},
           "train": {"batch_size": 3, "max_steps": 2, "warmup_steps": 1, "log_every": 1, "val_every": 0,
                     "checkpoint_every": 0, "threads": 1, "group_views": True, "snapshots_min": [0]},
           "out": {"dir": str(tmp_path / "run"), "export": None}}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert main(["--config", str(path), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 2 and summary["samples_seen"] == 6  # synthetic samples are groups of one
    model, ckpt = load_model(tmp_path / "run" / "snapshot_0min.pt")
    assert model.cfg.coord_channels and ckpt["meta"]["step"] == 1
    assert dataclasses.asdict(model.cfg)["coord_channels"] is True
