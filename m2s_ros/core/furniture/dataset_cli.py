"""`m2s-dataset`: generate the per-step pose dataset, sample sheets, items and manuals; time the renderer.

  m2s-dataset generate --families chair stool --items 60 --seed 0 --out data/pose_v1 [--image-size 128]
                       [--points 512] [--divisions 10] [--cameras 20] [--workers 1] [--json]
  m2s-dataset sheet --out sheet.png [--seed 0] [--size 256] [--items ikea:Chair/agam ...]
  m2s-dataset item --family stool --seed 3 --out items/stool_3      (or --demo-stool [--stretchers])
  m2s-dataset manual --item ITEM_DIR_OR_IKEA_REF --out DIR [--seed 0]
  m2s-dataset bench [--size 576] [--n 30]                             (renderer images per second)
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time

log = logging.getLogger("m2s-dataset")


def _parser() -> argparse.ArgumentParser:
    from .generator import FAMILIES

    p = argparse.ArgumentParser(prog="m2s-dataset", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate the per-step pose dataset")
    g.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    g.add_argument("--items", type=int, default=60, help="total items, round-robin over the families")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True)
    g.add_argument("--image-size", type=int, default=128)
    g.add_argument("--points", type=int, default=512)
    g.add_argument("--divisions", type=int, default=10)
    g.add_argument("--cameras", type=int, default=20)
    g.add_argument("--max-components", type=int, default=6)
    g.add_argument("--test-fraction", type=float, default=0.1)
    g.add_argument("--shard-size", type=int, default=2000)
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--no-progress", action="store_true")
    g.add_argument("--json", action="store_true")
    s = sub.add_parser("sheet", help="write a sample sheet PNG")
    s.add_argument("--out", required=True)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--size", type=int, default=256)
    s.add_argument("--items", nargs="*", default=None, help="item folders or IKEA-Manual refs (default: one per family)")
    s.add_argument("--json", action="store_true")
    it = sub.add_parser("item", help="write one generated item (IKEA-Manual layout)")
    it.add_argument("--family", choices=list(FAMILIES), default="stool")
    it.add_argument("--seed", type=int, default=0)
    it.add_argument("--demo-stool", action="store_true")
    it.add_argument("--stretchers", action="store_true")
    it.add_argument("--out", required=True)
    it.add_argument("--json", action="store_true")
    m = sub.add_parser("manual", help="render an item's manual pages (cover + steps)")
    m.add_argument("--item", required=True)
    m.add_argument("--out", required=True)
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--json", action="store_true")
    b = sub.add_parser("bench", help="renderer images per second")
    b.add_argument("--size", type=int, default=576)
    b.add_argument("--n", type=int, default=30)
    b.add_argument("--json", action="store_true")
    return p


def _generate(a: argparse.Namespace) -> dict:
    from .dataset import DatasetConfig, generate_dataset

    cfg = DatasetConfig(families=list(a.families), items=a.items, seed=a.seed, image_size=a.image_size,
                        points=a.points, divisions=a.divisions, cameras=a.cameras, max_components=a.max_components,
                        test_fraction=a.test_fraction, shard_size=a.shard_size)
    summary = generate_dataset(cfg, a.out, progress=not a.no_progress, workers=a.workers)
    summary = {k: v for k, v in summary.items() if k != "test_items"}
    summary["out"] = str(a.out)
    return summary


def _sheet(a: argparse.Namespace) -> dict:
    from .item import load_item
    from .render import sample_sheet

    items = [load_item(r) for r in a.items] if a.items else None
    path = sample_sheet(a.out, items=items, seed=a.seed, size=a.size)
    return {"out": str(path)}


def _item(a: argparse.Namespace) -> dict:
    from .generator import demo_stool, generate_item
    from .item import write_item

    item = demo_stool(a.stretchers) if a.demo_stool else generate_item(a.family, a.seed)
    out = write_item(item, a.out)
    return {"out": str(out), "name": item.name, "parts_ct": item.parts_ct, "assembly_tree": item.assembly_tree}


def _manual(a: argparse.Namespace) -> dict:
    from .item import load_item
    from .render import render_manual

    item = load_item(a.item)
    paths = render_manual(item, a.out, seed=a.seed)
    return {"out": str(a.out), "pages": [str(p) for p in paths]}


def _bench(a: argparse.Namespace) -> dict:
    from .generator import FAMILIES, generate_item
    from .render import render_item

    items = [generate_item(f, 11) for f in FAMILIES]
    render_item(items[0], size=a.size)  # warm-up
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(a.n):
        render_item(items[k % len(items)], seed=k, size=a.size)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    # CPU time too: on a shared machine wall time depends on the other processes
    return {"size": a.size, "images": a.n, "seconds": round(dt, 3), "images_per_second": round(a.n / dt, 2),
            "cpu_seconds": round(dc, 3), "images_per_cpu_second": round(a.n / max(dc, 1e-9), 2)}


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    a = _parser().parse_args(argv)
    try:
        result = {"generate": _generate, "sheet": _sheet, "item": _item, "manual": _manual, "bench": _bench}[a.cmd](a)
    except (FileNotFoundError, KeyError, ValueError) as e:
        log.error("%s", e)
        if getattr(a, "json", False):
            print(json.dumps({"ok": False, "error": {"code": type(e).__name__, "message": str(e)}}))
        return 1
    if a.cmd == "generate":
        log.info("%d train + %d test samples in %.1f s: %.1f samples/s -> %s", result["samples"]["train"],
                 result["samples"]["test"], result["seconds"], result["samples_per_second"], result["out"])
    else:
        log.info("%s", {k: v for k, v in result.items() if k != "pages"})
    if a.json:
        print(json.dumps({"ok": True, **result}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
