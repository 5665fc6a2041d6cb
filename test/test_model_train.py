"""m2s-train end to end on synthetic samples: config, schedule, metrics log, export, resume."""
from __future__ import annotations

import json

import pytest
import torch
import yaml

from m2s_ros.core.model.checkpoint import load_model, read_checkpoint
from m2s_ros.core.model.train import lr_factor, main

TINY = {"image_size": 64, "n_points": 128, "width_mult": 0.35, "aspp_channels": 32, "d_model": 64, "sa1": [32, 8],
        "sa2": [8, 8], "point_widths1": [32, 32], "point_widths2": [64, 64], "point_widths3": [64], "n_heads": 4,
        "ff_dim": 128, "head_hidden": [64, 32]}


def test_lr_schedule_warmup_then_cosine():
    assert lr_factor(0, 10, 0.0, 0.1) == pytest.approx(0.1)
    assert lr_factor(9, 10, 0.0, 0.1) == pytest.approx(1.0)
    assert lr_factor(50, 10, 0.5, 0.0) == pytest.approx(0.5)
    assert lr_factor(99, 10, 1.0, 0.05) == pytest.approx(0.05)


def test_train_export_and_resume(tmp_path, capsys):
    cfg = {"name": "t", "seed": 3, "data": {"synthetic": 12, "val_items_fraction": 0.34, "max_val_samples": 4},
           "model": {"variant": "ours", **TINY},
           "train": {"batch_size": 4, "max_steps": 3, "warmup_steps": 1, "log_every": 1, "val_every": 0,
                     "checkpoint_every": 0, "threads": 1},
           "out": {"dir": str(tmp_path / "run"), "export": str(tmp_path / "model.pt"), "export_fp16": True}}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert main(["--config", str(path), "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 3 and summary["export"] == str(tmp_path / "model.pt")
    ckpt = read_checkpoint(tmp_path / "model.pt")
    assert ckpt["dtype"] == "float16" and ckpt["train_config"]["seed"] == 3 and "optimizer" not in ckpt
    assert all(v.dtype == torch.float16 for v in ckpt["state_dict"].values() if v.is_floating_point())
    model, _ = load_model(tmp_path / "model.pt")
    assert model.cfg.d_model == 64
    log = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "total" in r] == [1, 2, 3]
    assert log[-1].get("final") and "all" in log[-1]["val"]
    # resume continues from the saved step to the new max_steps
    assert main(["--config", str(path), "--resume", "--set", "train.max_steps=5", "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 5 and summary["samples_seen"] == 20


def test_unknown_config_key_fails(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"model": {"variant": "ours", "nonsense": 1}}))
    with pytest.raises(ValueError, match="nonsense"):
        main(["--config", str(path)])
