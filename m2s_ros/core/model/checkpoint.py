"""Model checkpoints: the model's config and weights in one file, never optimizer state.

Format (a plain dict, loadable with `torch.load(weights_only=True)`):
`{"format": "m2s_pose/1", "model_config": {...}, "train_config": {...}, "state_dict": {...}, "dtype": "float32" |
"float16", "meta": {step, samples_seen, train_time_s, data_root, data_seed, metrics, ...}}`.
An fp16 checkpoint is converted back to float32 on load (CPU inference runs in float32).
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from .net import ModelConfig, PoseNet, build_model

FORMAT = "m2s_pose/1"


def save_checkpoint(path: str | Path, model: PoseNet, train_config: dict[str, Any] | None = None,
                    meta: dict[str, Any] | None = None, fp16: bool = False) -> Path:
    """Write config + weights atomically (a crash never leaves a half-written checkpoint)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        state[k] = v.half() if fp16 and v.is_floating_point() else v.clone()
    ckpt = {"format": FORMAT, "model_config": model.cfg.to_dict(), "train_config": train_config or {},
            "state_dict": state, "dtype": "float16" if fp16 else "float32", "meta": meta or {}}
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(ckpt, tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a shipped model must be readable by all
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict (tensors on CPU); raises ValueError for a file that is not one of ours."""
    ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not an m2s pose checkpoint (format {FORMAT})")
    return ckpt


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[PoseNet, dict[str, Any]]:
    """(model in eval mode, float32, on device; the checkpoint dict)."""
    ckpt = read_checkpoint(path)
    model = build_model(ModelConfig.from_dict(ckpt["model_config"]))
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in ckpt["state_dict"].items()}
    model.load_state_dict(state)
    model.to(device).eval()
    return model, ckpt
