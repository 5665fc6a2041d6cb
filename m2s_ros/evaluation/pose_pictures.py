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


def save_drawing_search_picture(out: str | Path, seed: int = 0, size: int = 576) -> Path:
    """The drawing-decided pipeline on the demo stool's second step, in three panels: the drawing with the
    largest component's hypotheses (each turn's template at its best place, grey), the best render over the
    drawing (red), and each component's points placed by the final poses (one colour each)."""
    import cv2

    from m2s_ros.core.furniture.dataset import component_cloud, part_samples
    from m2s_ros.core.furniture.generator import demo_stool
    from m2s_ros.core.assembly.prepare import step_drawing
    from m2s_ros.core.geometry import invert, transform_points
    from m2s_ros.core.model.drawing import Correlator, Drawing, DrawingPoseEstimator, EdgeModel, estimate_views, \
        view_rotation

    item = demo_stool()
    comps = item.tree_steps()[1]
    parts = sorted(p for c in comps for p in c)
    image = step_drawing(item, parts, seed, size)
    samples = part_samples(item, 800)
    clouds = [component_cloud(item, c, samples, 800) for c in comps]
    comp_meshes = [[item.meshes[p] for p in c] for c in comps]
    equiv = [int(item.equivalence[c[0]]) * 10 + len(c) for c in comps]
    est = DrawingPoseEstimator()
    poses = est.estimate(image, clouds, equiv, meshes=comp_meshes)
    drawing = Drawing.from_image(image)
    S = drawing.size
    base = cv2.cvtColor(np.where(drawing.ink, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    # panel 1: hypotheses of the largest component at the estimated scale
    cs = est._components(clouds, equiv, comp_meshes)
    big = int(np.argmax([c.area for c in cs]))
    a, e, _ = estimate_views(drawing, top=1)[0]
    hyp = est._orientations(cs[big], view_rotation(a, e))
    s = float(est.last_debug["s"])
    model = EdgeModel(cs[big].mesh)
    tmpls = [(model.points(R, 1.0 / s) @ R.T)[:, :2] * s for R in hyp]
    p1 = base.copy()
    for (sc, uv), tm in sorted(zip(Correlator(drawing.prox).best(tmpls), tmpls), key=lambda x: x[0][0])[-6:]:
        q = np.floor(tm + uv).astype(int)
        q = q[(q >= 0).all(1) & (q < S).all(1)]
        p1[q[:, 1], q[:, 0]] = (170, 170, 170)
    # panel 2: the best render over the drawing
    d = est.last_debug
    _, edge = est._render(cs, d["R"], d["t"], d["s"], S)
    p2 = base.copy()
    p2[edge] = (0, 0, 255)
    # panel 3: the final points
    p3 = base.copy()
    colours = [(0, 160, 0), (200, 80, 0), (0, 120, 220), (160, 0, 160), (0, 160, 160), (120, 120, 0)]
    for k, p in enumerate(poses):
        pts = transform_points(p.T_cam_canon @ invert(p.T_mesh_canon), clouds[k])
        uv = np.floor(pts[:, :2] * d["s"] + S / 2).astype(int)
        uv = uv[(uv >= 0).all(1) & (uv < S).all(1)]
        for u, v in uv:
            cv2.circle(p3, (int(u), int(v)), 1, colours[k % len(colours)], -1)
    labels = ("hypotheses (largest component)", "best render over the drawing", "final poses: points")
    panels = []
    for img, text in zip((p1, p2, p3), labels):
        img = cv2.resize(img, (384, 384), interpolation=cv2.INTER_NEAREST)
        cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(panels, axis=1))
    return out
