"""A picture of the pose model at work: test drawings with each component's points placed by the target (green)
and by the model (red), projected with the drawing's own orthographic camera.

`python -m m2s_ros.evaluation.pose_pictures --data data/pose_v1 [--checkpoint PATH] [--n 12] --out sheet.png`
(also `m2s-eval pose ... --pictures sheet.png`).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from m2s_ros.core.model.checkpoint import load_model
from m2s_ros.core.model.data import collate, load_split
from m2s_ros.core.model.evaluate import step_records
from m2s_ros.core.model.losses import apply_pose
from m2s_ros.core.model.net import PoseNet


def spread_indices(n_total: int, n: int) -> list[int]:
    """n sample indices spread evenly over a split (the split is ordered by item, so families vary)."""
    return sorted({int(i) for i in np.linspace(0, n_total - 1, min(n, n_total))})


@torch.no_grad()
def save_prediction_sheet(model: PoseNet, data: str | Path, out: str | Path, n: int = 12, split: str = "test",
                          columns: int = 4) -> Path:
    """Write a PNG grid of n test steps; returns its path. Titles give the step's family and mean Chamfer."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from m2s_ros.core.furniture.dataset import PoseStepDataset

    ds = PoseStepDataset(str(data), split)
    idx = spread_indices(len(ds), n)
    samples = load_split(data, split, model.cfg.image_size, model.cfg.n_points, 0, max_samples=max(idx) + 1,
                         progress=False)
    chosen = [samples[i] for i in idx]
    model.eval()
    rows = int(np.ceil(len(chosen) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.4 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, i, s in zip(axes.ravel(), idx, chosen):
        b = collate([s])
        pred = model(b["image"] if model.uses_image else None, b["points"], b["mask"], b["equiv"])
        rec = step_records(pred["R"], pred["t"], b)[0]
        S = ds.image_size
        scale = ds.scale(i)
        ax.imshow(ds.image(i), cmap="gray", vmin=0, vmax=255)
        T = b["T_cam_canon"][0]
        for c in range(len(s.equiv)):
            pts = b["points"][0, c, ::4]
            gt = apply_pose(T[c, :3, :3], T[c, :3, 3], pts).numpy() * scale + S / 2
            pr = apply_pose(pred["R"][0, c], pred["t"][0, c], pts).numpy() * scale + S / 2
            ax.scatter(gt[:, 0], gt[:, 1], s=1.5, c="tab:green", alpha=0.6, linewidths=0)
            ax.scatter(pr[:, 0], pr[:, 1], s=1.5, c="tab:red", alpha=0.6, linewidths=0)
        ax.set_xlim(0, S)
        ax.set_ylim(S, 0)
        ax.set_title(f"{s.family} {len(s.equiv)} parts\nmean CD {np.mean(rec['cd']):.3f}", fontsize=8)
    fig.suptitle("green: target pose, red: model (CD < 0.01 counts as accurate)", fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pose_pictures", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None, help="default: the shipped model")
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--split", default="test")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from m2s_ros.core.model.inference import DEFAULT_CHECKPOINT

    model, _ = load_model(args.checkpoint or DEFAULT_CHECKPOINT)
    print(save_prediction_sheet(model, args.data, args.out, args.n, args.split))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
