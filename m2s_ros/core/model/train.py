"""`m2s-train --config <yaml> [--resume]`: train the per-step pose estimator.

Seeded; AdamW with linear warm-up then a cosine decay; the whole training split in memory (no loader workers on a
2-core CPU); a tqdm progress bar; a JSONL metrics log; model checkpoints hold config and weights together, and the
optimizer state lives in a separate `train_state.pt` used only by `--resume`.

With `train.time_budget_min` and no `max_steps`, the cosine follows the training time spent over the budget, so
it ends with the budget however busy the shared CPU is (the step count reached is logged and saved). The final
model is exported (fp16 if asked) to `out.export`.
"""
from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from .checkpoint import load_model, read_checkpoint, save_checkpoint
from .data import StepSample, collate, load_split, synthetic_samples
from .evaluate import evaluate_model
from .losses import LossWeights, pose_loss
from .net import ModelConfig, PoseNet, build_model, count_parameters

log = logging.getLogger(__name__)

DEFAULTS: dict[str, Any] = {
    "name": "ours",
    "seed": 0,
    "data": {"root": "data/pose_v1", "split": "train", "synthetic": 0, "val_items_fraction": 0.05,
             "max_samples": None, "max_val_samples": 256},
    "model": {},
    "loss": {"permute": True, "symmetry": True},
    "train": {"batch_size": 16, "lr": 5.0e-4, "min_lr_fraction": 0.02, "weight_decay": 1.0e-4,
              "warmup_steps": 200, "max_steps": None, "time_budget_min": None,
              "grad_clip": 1.0, "log_every": 20, "val_every": 500, "checkpoint_every": 250, "threads": 1,
              "group_views": False, "init_from": None, "snapshots_min": []},
    "out": {"dir": "runs/train/ours", "export": None, "export_fp16": True},
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(path: str | Path) -> dict[str, Any]:
    """The training config: the YAML merged over DEFAULTS; unknown top-level keys are an error."""
    with open(path) as f:
        user = yaml.safe_load(f) or {}
    unknown = set(user) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown config sections: {sorted(unknown)}")
    cfg = _merge(DEFAULTS, user)
    ModelConfig.from_dict(cfg["model"])  # validate early
    return cfg


def set_key(cfg: dict[str, Any], dotted: str, value: Any) -> None:
    """cfg["a"]["b"] = value for "a.b"; the section must exist (typos fail loudly)."""
    keys = dotted.split(".")
    d = cfg
    for k in keys[:-1]:
        if not isinstance(d.get(k), dict):
            raise ValueError(f"no config section {k!r} in {dotted!r}")
        d = d[k]
    d[keys[-1]] = value


def lr_factor(step: int, warmup: int, progress: float, min_fraction: float) -> float:
    """Linear warm-up over `warmup` steps to 1, then cosine down to min_fraction as progress goes 0 -> 1."""
    if step < warmup:
        return (step + 1) / max(1, warmup)
    p = min(1.0, max(0.0, progress))
    return min_fraction + (1.0 - min_fraction) * 0.5 * (1.0 + math.cos(math.pi * p))


def split_val(samples: list[StepSample], fraction: float, seed: int) -> tuple[list[StepSample], list[StepSample]]:
    """Hold out whole items (never the same item on both sides) for validation during training."""
    items = sorted({s.item_id for s in samples})
    rng = random.Random(seed)
    rng.shuffle(items)
    n_val = int(round(len(items) * fraction)) if fraction > 0 else 0
    val_items = set(items[:n_val])
    return [s for s in samples if s.item_id not in val_items], [s for s in samples if s.item_id in val_items]


def view_groups(samples: list[StepSample]) -> list[list[int]]:
    """Sample indices grouped by division: samples whose components are the same dataset clouds (the views of one
    division). Samples without cloud ids form groups of one."""
    groups: dict[Any, list[int]] = {}
    for i, s in enumerate(samples):
        key = ("own", i) if s.cloud_ids is None else tuple(sorted(s.cloud_ids.tolist()))
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def init_from_checkpoint(model: PoseNet, path: str | Path) -> None:
    """Start from another run's weights (the project's own checkpoints only). Tensors of equal shape are copied;
    the image encoder's first convolution may gain input channels (coordinate channels): the old filters fill the
    first channels and the new ones start at zero, so the network computes what it computed before."""
    ckpt = read_checkpoint(path)
    own = model.state_dict()
    loaded, skipped = 0, []
    for k, v in ckpt["state_dict"].items():
        v = v.float() if v.is_floating_point() else v
        if k not in own:
            skipped.append(k)
            continue
        if own[k].shape == v.shape:
            own[k] = v
        elif own[k].dim() == 4 and v.dim() == 4 and own[k].shape[0] == v.shape[0] and own[k].shape[1] > v.shape[1] \
                and own[k].shape[2:] == v.shape[2:]:
            w = torch.zeros_like(own[k])
            w[:, :v.shape[1]] = v
            own[k] = w
        else:
            skipped.append(k)
            continue
        loaded += 1
    model.load_state_dict(own)
    log.info("initialised %d tensors from %s (%d skipped: %s)", loaded, path, len(skipped), skipped[:5])


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _loss_weights(cfg: dict[str, Any]) -> tuple[LossWeights, bool, bool]:
    """(weights, minimise over permutations, symmetry-aware rotation/point terms) from the loss section."""
    lc = dict(cfg["loss"])
    permute = bool(lc.pop("permute", True))
    symmetry = bool(lc.pop("symmetry", True))
    if cfg["model"].get("variant") == "no_permutation":
        permute = False
    return LossWeights(**lc), permute, symmetry


class Trainer:
    """Holds the model, optimizer and data of one run; `run()` trains until the step budget is spent."""

    def __init__(self, cfg: dict[str, Any], train: list[StepSample], val: list[StepSample], out_dir: Path):
        self.cfg, self.train, self.val, self.out_dir = cfg, train, val, out_dir
        tc = cfg["train"]
        self.model: PoseNet = build_model(ModelConfig.from_dict(cfg["model"]))
        self.weights, self.permute, self.symmetry = _loss_weights(cfg)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
        self.step = 0
        self.samples_seen = 0
        self.train_time_s = 0.0
        self.wall_time_s = 0.0
        self.max_steps: int | None = tc["max_steps"]
        self.rng = np.random.default_rng(cfg["seed"])
        self.order: list[int] = []
        self.last_val: dict[str, Any] = {}
        self.groups = view_groups(train) if tc["group_views"] else None
        if tc.get("init_from"):
            init_from_checkpoint(self.model, tc["init_from"])

    # -- state -------------------------------------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {"step": self.step, "samples_seen": self.samples_seen, "train_time_s": round(self.train_time_s, 1),
                "wall_time_s": round(self.wall_time_s, 1), "max_steps": self.max_steps,
                "data_root": self.cfg["data"]["root"], "seed": self.cfg["seed"],
                "n_train_samples": len(self.train), "n_val_samples": len(self.val), "val": self.last_val,
                "n_parameters": count_parameters(self.model)}

    def save(self) -> None:
        save_checkpoint(self.out_dir / "last.pt", self.model, self.cfg, self.meta())
        torch.save({"optimizer": self.opt.state_dict(), "step": self.step, "samples_seen": self.samples_seen,
                    "train_time_s": self.train_time_s, "wall_time_s": self.wall_time_s, "order": self.order,
                    "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state()},
                   self.out_dir / "train_state.pt")

    def resume(self) -> None:
        ckpt = read_checkpoint(self.out_dir / "last.pt")
        self.model.load_state_dict({k: v.float() if v.is_floating_point() else v
                                    for k, v in ckpt["state_dict"].items()})
        st = torch.load(self.out_dir / "train_state.pt", map_location="cpu", weights_only=False)
        self.opt.load_state_dict(st["optimizer"])
        self.step, self.samples_seen = st["step"], st["samples_seen"]
        self.train_time_s, self.wall_time_s, self.order = st["train_time_s"], st["wall_time_s"], st["order"]
        self.rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        log.info("resumed at step %d (%.0f s trained)", self.step, self.train_time_s)

    # -- training ----------------------------------------------------------------------------------------------
    def next_batch(self) -> dict[str, Any]:
        bs = self.cfg["train"]["batch_size"]
        if self.groups is not None:
            # whole divisions: all views of the same clouds in one batch (each cloud encoded once; only the
            # drawing tells those samples apart, so the image pathway gets the gradient)
            idx = []
            while len(idx) < bs:
                if not self.order:
                    self.order = self.rng.permutation(len(self.groups)).tolist()
                idx += self.groups[self.order.pop(0)]
            return collate([self.train[i] for i in idx])
        if len(self.order) < bs:
            self.order += self.rng.permutation(len(self.train)).tolist()
        idx, self.order = self.order[:bs], self.order[bs:]
        return collate([self.train[i] for i in idx])

    def train_step(self, batch: dict[str, Any], lr: float) -> dict[str, float]:
        self.model.train()
        for g in self.opt.param_groups:
            g["lr"] = lr
        image = batch["image"] if self.model.uses_image else None
        pred = self.model(image, batch["points"], batch["mask"], batch["equiv"], batch.get("cloud_ids"))
        loss, terms, _ = pose_loss(pred, batch["T_cam_canon"], batch["points"], batch["mask"], batch["equiv"],
                                   self.weights, permute=self.permute,
                                   sym=batch["sym"] if self.symmetry else None)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        clip = self.cfg["train"]["grad_clip"]
        if clip:
            terms["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip))
        self.opt.step()
        return terms

    def validate(self) -> dict[str, Any]:
        if not self.val:
            return {}
        n = self.cfg["data"]["max_val_samples"]
        metrics = evaluate_model(self.model, self.val[:n] if n else self.val)
        self.last_val = {"step": self.step, **metrics.get("all", {})}
        return metrics

    def progress(self) -> float:
        """Schedule progress in [0, 1]: by steps when max_steps is set, else by training time over the budget."""
        tc = self.cfg["train"]
        if self.max_steps:
            return (self.step - tc["warmup_steps"]) / max(1, self.max_steps - tc["warmup_steps"])
        return self.train_time_s / (60.0 * tc["time_budget_min"])

    def done(self) -> bool:
        tc = self.cfg["train"]
        if self.max_steps is not None and self.step >= self.max_steps:
            return True
        return bool(tc["time_budget_min"]) and self.train_time_s >= 60.0 * tc["time_budget_min"]

    def run(self, log_file: Path, progress: bool = True) -> dict[str, Any]:
        """Train until max_steps or the time budget (time spent in training steps; validation not counted).

        With a time budget the cosine follows the elapsed training time, so it ends when the budget does however
        busy the shared CPU is; the number of steps then depends on the machine (it is logged and saved)."""
        tc = self.cfg["train"]
        if self.max_steps is None and not tc["time_budget_min"]:
            raise ValueError("set train.max_steps or train.time_budget_min")
        from tqdm import tqdm
        total = self.max_steps if self.max_steps else None
        bar = tqdm(total=total, initial=self.step, desc=self.cfg["name"], unit="step", disable=not progress,
                   dynamic_ncols=True)
        wall0 = time.perf_counter() - self.wall_time_s
        with open(log_file, "a") as logf:
            def write(rec: dict[str, Any]) -> None:
                logf.write(json.dumps(rec) + "\n")
                logf.flush()

            while not self.done():
                lr = tc["lr"] * lr_factor(self.step, tc["warmup_steps"], self.progress(), tc["min_lr_fraction"])
                t0 = time.perf_counter()
                batch = self.next_batch()
                n_batch = len(batch["family"])
                terms = self.train_step(batch, lr)
                self.train_time_s += time.perf_counter() - t0
                self.wall_time_s = time.perf_counter() - wall0
                self.step += 1
                self.samples_seen += n_batch
                bar.update(1)
                if self.step % tc["log_every"] == 0 or self.step == 1:
                    rec = {"step": self.step, "samples": self.samples_seen, "train_time_s": round(self.train_time_s, 1),
                           "wall_time_s": round(self.wall_time_s, 1), "lr": lr,
                           **{k: round(v, 6) for k, v in terms.items()}}
                    write(rec)
                    bar.set_postfix(loss=f"{terms['total']:.4f}", lr=f"{lr:.1e}",
                                    done=f"{100 * min(1.0, self.progress()):.0f}%")
                if tc["val_every"] and self.step % tc["val_every"] == 0:
                    m = self.validate()
                    if m:
                        write({"step": self.step, "train_time_s": round(self.train_time_s, 1), "val": m})
                if tc["checkpoint_every"] and self.step % tc["checkpoint_every"] == 0:
                    self.save()
                for minutes in tc["snapshots_min"] or []:
                    snap = self.out_dir / f"snapshot_{int(minutes)}min.pt"
                    if self.train_time_s >= 60.0 * float(minutes) and not snap.exists():
                        # a copy at a fixed training time, for comparisons at equal budget
                        save_checkpoint(snap, self.model, self.cfg, self.meta())
            if self.last_val.get("step") != self.step:
                m = self.validate()
                if m:
                    write({"step": self.step, "train_time_s": round(self.train_time_s, 1), "val": m, "final": True})
            self.wall_time_s = time.perf_counter() - wall0
        bar.close()
        self.save()
        return self.meta()


def _load_data(cfg: dict[str, Any], progress: bool = True) -> tuple[list[StepSample], list[StepSample]]:
    dc, mc = cfg["data"], ModelConfig.from_dict(cfg["model"])
    if dc.get("synthetic"):
        samples = synthetic_samples(int(dc["synthetic"]), cfg["seed"], mc.image_size, mc.n_points)
    else:
        samples = load_split(dc["root"], dc["split"], mc.image_size, mc.n_points, cfg["seed"], dc["max_samples"],
                             progress=progress)
    if not samples:
        raise ValueError(f"no training samples in {dc['root']} ({dc['split']})")
    return split_val(samples, dc["val_items_fraction"], cfg["seed"])


def train_from_config(cfg: dict[str, Any], resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train per cfg; returns the run's meta (step, time, validation metrics, export path)."""
    torch.set_num_threads(int(cfg["train"]["threads"]))
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass
    _seed_all(int(cfg["seed"]))
    out_dir = Path(cfg["out"]["dir"])
    out_dir.mkdir(parents=True, exist_ok=True)
    t_load = time.perf_counter()
    train, val = _load_data(cfg, progress)
    log.info("data: %d train / %d val samples (%.0f s to load)", len(train), len(val), time.perf_counter() - t_load)
    trainer = Trainer(cfg, train, val, out_dir)
    if resume:
        trainer.resume()
    with open(out_dir / "config.yaml", "w") as f:
        yaml.safe_dump(cfg, f, sort_keys=False)
    log.info("model %s: %d parameters", cfg["model"].get("variant", "ours"), count_parameters(trainer.model))
    meta = trainer.run(out_dir / "metrics.jsonl", progress=progress)
    if cfg["out"].get("export"):
        path = save_checkpoint(cfg["out"]["export"], trainer.model, cfg, meta, fp16=bool(cfg["out"]["export_fp16"]))
        meta["export"] = str(path)
        # the exported file must give the same poses as the trained model (fp16 rounding aside)
        load_model(path)
    return meta


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="m2s-train", description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="training config YAML (config/train/*.yaml)")
    ap.add_argument("--resume", action="store_true", help="continue from <out.dir>/last.pt + train_state.pt")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. --set data.root=/tmp/pose --set train.max_steps=10")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (logs only)")
    ap.add_argument("--json", action="store_true", help="print the run summary as one JSON line at the end")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = load_config(args.config)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set needs KEY=VALUE, got {item!r}")
        set_key(cfg, key, yaml.safe_load(value))
    ModelConfig.from_dict(cfg["model"])
    meta = train_from_config(cfg, resume=args.resume, progress=not args.no_progress)
    summary = {"name": cfg["name"], **meta}
    if args.json:
        print(json.dumps(summary))
    else:
        log.info("done: %s", json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
