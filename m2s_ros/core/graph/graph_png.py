"""PNG drawing of an assembly graph: the tree top-down (root at the top), leaves labelled with part names, and
equivalent parts linked by dashed arcs under the leaves."""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # headless: nodes have no display
import matplotlib.pyplot as plt  # noqa: E402

from .tree import Nested, leaves  # noqa: E402


Point = tuple[float, float]


def _layout(tree: Nested) -> tuple[dict[int, Point], list[tuple[Point, Point]], list[tuple[float, float, int]], int]:
    """Positions: leaves on a row in written order, inner nodes above the mean of their children."""
    leaf_xy: dict[int, tuple[float, float]] = {}
    edges: list[tuple[tuple[float, float], tuple[float, float]]] = []
    inner: list[tuple[float, float, int]] = []
    counter = [0]

    def height(n: Nested) -> int:
        return 0 if not isinstance(n, list) else 1 + max(height(c) for c in n)

    top = height(tree)

    def place(n: Nested) -> tuple[float, float]:
        if not isinstance(n, list):
            xy = (float(counter[0]), 0.0)
            counter[0] += 1
            leaf_xy[n] = xy
            return xy
        kids = [place(c) for c in n]
        xy = (sum(k[0] for k in kids) / len(kids), float(height(n)))
        for k in kids:
            edges.append((xy, k))
        inner.append((xy[0], xy[1], tuple(sorted(leaves(n)))))
        return xy

    place(tree)
    # Number steps as AssemblyGraph.steps() does (by height, then parts) so the picture matches the JSON.
    ranked = sorted(inner, key=lambda t: (t[1], t[2]))
    return leaf_xy, edges, [(x, y, i) for i, (x, y, _) in enumerate(ranked)], top


def draw_graph_png(tree: Nested | Mapping[str, Any], names: Mapping[int, str] | str | Path | None = None,
                   equivalence: Sequence[Sequence[int]] = (), title: str = "", dpi: int = 110,
                   *, path: str | Path | None = None) -> bytes:
    """PNG bytes of the drawing of ``tree`` (nested lists) with leaf ``names`` and ``equivalence`` links.

    Also accepts an assembly_graph JSON in place of the tree (names and equivalence are then read from it), and a
    file path in place of ``names`` or as ``path``: the PNG is then written there as well.
    """
    if isinstance(names, (str, Path)):
        path, names = names, None
    if isinstance(tree, Mapping):
        graph = tree
        tree = graph["tree"]
        names = names or {int(p["id"]): str(p.get("name", "")) for p in graph.get("parts", [])}
        equivalence = equivalence or graph.get("equivalence", [])
        if not title:
            prov = graph.get("provenance", {})
            title = f"{graph.get('item', '')} ({prov.get('backend', '?')}{', oracle' if prov.get('oracle') else ''})"
    names = names or {}
    leaf_xy, edges, inner, top = _layout(tree)
    n_leaves = max(1, len(leaf_xy))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.1 * n_leaves), max(3.0, 1.0 + 0.9 * (top + 1))), dpi=dpi)
    for (x0, y0), (x1, y1) in edges:
        ax.plot([x0, x1], [y0, y1], color="#555555", lw=1.2, zorder=1)
    for x, y, k in inner:
        ax.scatter([x], [y], s=260, color="#2b6cb0", zorder=2)
        ax.text(x, y, str(k), color="white", ha="center", va="center", fontsize=8, zorder=3)
    for pid, (x, y) in leaf_xy.items():
        ax.scatter([x], [y], s=200, color="#dd6b20", marker="s", zorder=2)
        ax.text(x, y, str(pid), color="white", ha="center", va="center", fontsize=8, zorder=3)
        label = names.get(pid, "")
        if label:
            ax.text(x, y - 0.18, label, ha="right", va="top", rotation=40, fontsize=7)
    for g in equivalence:
        g = [p for p in g if p in leaf_xy]
        for a, b in zip(g, g[1:]):
            (xa, _), (xb, _) = leaf_xy[a], leaf_xy[b]
            xs = [xa, (xa + xb) / 2, xb]
            depth = -0.25 - 0.08 * abs(xb - xa)
            ax.plot(xs, [-0.12, depth, -0.12], ls="--", color="#38a169", lw=1.0, zorder=1)
    ax.set_title(title or f"assembly graph ({len(leaves(tree))} parts, {len(inner)} steps)", fontsize=9)
    ax.set_xlim(-0.8, n_leaves - 0.2)
    ax.set_ylim(-1.2 - 0.1 * n_leaves, top + 0.6)
    ax.axis("off")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data
