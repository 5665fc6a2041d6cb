"""Procedural flat-pack furniture: six families with varied proportions and styles.

Every item stands on z = 0 with z up, in metres. Parts are watertight trimesh boxes, cylinders and tapered
legs. Equivalent parts are placed copies of one prototype mesh (same vertices and faces, only a rigid motion
apart), so they are truly identical. Each builder states which parts touch (the contact graph) and orders the
assembly tree as a manual would, with subassemblies. Sizes suit an xArm gripper (85 mm opening): legs and sticks
25-45 mm thick, boards 15-25 mm thick.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from .item import Item

log = logging.getLogger(__name__)

FAMILIES = ("chair", "stool", "table", "bench", "shelf", "box")
EMBED = 0.008  # stretchers and rails sink this far into what they join (a dowel joint), so they touch


def _T(xyz=(0.0, 0.0, 0.0), rot_deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rot_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


@dataclass
class _Builder:
    rng: np.random.Generator
    names: list[str] = field(default_factory=list)
    keys: list[tuple] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    protos: dict[tuple, trimesh.Trimesh] = field(default_factory=dict)
    connections: list[tuple[int, int]] = field(default_factory=list)

    def u(self, lo: float, hi: float, q: float = 0.001) -> float:
        """Uniform in [lo, hi], rounded to q (so repeated dimensions give identical prototypes)."""
        return float(np.round(self.rng.uniform(lo, hi) / q) * q)

    def proto(self, kind: str, *dims: float) -> tuple:
        key = (kind, *[round(float(d), 6) for d in dims])
        if key not in self.protos:
            if kind == "box":
                m = trimesh.creation.box(extents=dims[:3])
            elif kind == "cyl":  # radius, height, along z
                m = trimesh.creation.cylinder(radius=dims[0], height=dims[1], sections=int(dims[2]) if len(dims) > 2 else 24)
            elif kind == "taper":  # square leg along z: top side, bottom side, height; origin at the centre
                m = trimesh.creation.box(extents=(dims[0], dims[0], dims[2]))
                v = m.vertices.copy()
                lo = v[:, 2] < 0
                v[lo, :2] *= dims[1] / dims[0]
                m = trimesh.Trimesh(v, m.faces, process=False)
            elif kind == "ctaper":  # round tapered leg: top radius, bottom radius, height
                m = trimesh.creation.cylinder(radius=dims[0], height=dims[2], sections=24)
                v = m.vertices.copy()
                lo = v[:, 2] < 0
                v[lo, :2] *= dims[1] / dims[0]
                m = trimesh.Trimesh(v, m.faces, process=False)
            else:
                raise ValueError(kind)
            self.protos[key] = m
        return key

    def add(self, name: str, key: tuple, T: np.ndarray) -> int:
        self.names.append(name)
        self.keys.append(key)
        self.poses.append(np.asarray(T, float))
        return len(self.names) - 1

    def connect(self, a: int, *others: int) -> None:
        for b in others:
            self.connections.append((min(a, b), max(a, b)))

    def build(self, name: str, family: str, tree: list, meta: dict) -> Item:
        meshes = []
        for key, T in zip(self.keys, self.poses):
            p = self.protos[key]
            v = p.vertices @ T[:3, :3].T + T[:3, 3]
            meshes.append(trimesh.Trimesh(v, p.faces.copy(), process=False))
        group_of: dict[tuple, int] = {}
        equivalence = [group_of.setdefault(k, len(group_of)) for k in self.keys]
        meta = dict(meta)
        meta["part_local_poses"] = [T.tolist() for T in self.poses]
        return Item(name=name, family=family, meshes=meshes, assembly_tree=tree, equivalence=equivalence,
                    connections=sorted(set(self.connections)), part_names=list(self.names), up_axis="z",
                    meta=meta)


# ------------------------------------------------------------------------------------------ shared pieces

def _leg_proto(b: _Builder, height: float, style: str, a: float) -> tuple:
    if style == "square":
        return b.proto("box", a, a, height)
    if style == "round":
        return b.proto("cyl", a / 2, height, 24)
    if style == "taper":
        return b.proto("taper", a, round(a * 0.7, 4), height)
    return b.proto("ctaper", a / 2, round(a * 0.35, 4), height)


def _stick_proto(b: _Builder, length: float, s: float, round_: bool, axis: str) -> tuple[tuple, tuple]:
    """A stick (stretcher, rail) along `axis`: its prototype and the rotation that lays it there."""
    if round_:
        key = b.proto("cyl", s / 2, length, 20)
        rot = {"x": (0, 90, 0), "y": (90, 0, 0), "z": (0, 0, 0)}[axis]
    else:
        key = b.proto("box", length, s, s)
        rot = {"x": (0, 0, 0), "y": (0, 0, 90), "z": (0, 90, 0)}[axis]
    return key, rot


def _flat(tree: list) -> list[int]:
    out = []
    for n in tree:
        out.extend(_flat(n) if isinstance(n, list) else [n])
    return out


# ------------------------------------------------------------------------------------------ families

def _stool(b: _Builder) -> tuple[list, dict]:
    """FLISAT-like stool: a seat on four identical legs, optionally with two or four stretchers."""
    H = b.u(0.30, 0.50)
    t = b.u(0.018, 0.025)
    round_seat = b.rng.random() < 0.3
    a = b.u(0.028, 0.042)
    style = str(b.rng.choice(["square", "round", "taper"]))
    if round_seat:
        R = b.u(0.15, 0.21)
        seat = b.add("seat", b.proto("cyl", R, t, 48), _T((0, 0, H - t / 2)))
        off = (R - a * 0.9) / np.sqrt(2) * b.u(0.80, 0.92, 0.01)
        halfx = halfy = off
    else:
        sx, sy = b.u(0.28, 0.40), b.u(0.26, 0.40)
        seat = b.add("seat", b.proto("box", sx, sy, t), _T((0, 0, H - t / 2)))
        inset = b.u(0.01, 0.04)
        halfx, halfy = sx / 2 - a / 2 - inset, sy / 2 - a / 2 - inset
    lh = H - t
    legkey = _leg_proto(b, lh, style, a)
    corners = [(-halfx, -halfy), (halfx, -halfy), (halfx, halfy), (-halfx, halfy)]
    legs = [b.add(f"leg_{k}", legkey, _T((x, y, lh / 2), (0, 0, 90 * k))) for k, (x, y) in enumerate(corners)]
    b.connect(seat, *legs)
    n_str = int(b.rng.choice([0, 2, 2, 4]))
    s = b.u(0.025, 0.03)
    rnd = style != "square" and b.rng.random() < 0.7
    zs = b.u(0.10, 0.25) * lh / 0.45
    if style == "taper":  # the legs narrow downwards: keep the stretcher inside the leg at its height
        a_at = a * (0.7 + 0.3 * zs / lh)
    else:
        a_at = a
    strs: list[int] = []
    if n_str:
        k1, r1 = _stick_proto(b, 2 * halfy - a_at + 2 * EMBED, s, rnd, "y")
        for k, x in enumerate([-halfx, halfx]):
            strs.append(b.add(f"stretcher_side_{k}", k1, _T((x, 0, zs), r1)))
        b.connect(legs[0], strs[0]); b.connect(legs[3], strs[0])
        b.connect(legs[1], strs[1]); b.connect(legs[2], strs[1])
    if n_str == 4:
        k2, r2 = _stick_proto(b, 2 * halfx - a_at + 2 * EMBED, s, rnd, "x")
        z2 = zs + s * 1.2
        for k, y in enumerate([-halfy, halfy]):
            strs.append(b.add(f"stretcher_front_{k}" if k == 0 else "stretcher_back", k2, _T((0, y, z2), r2)))
        b.connect(legs[0], strs[2]); b.connect(legs[1], strs[2])
        b.connect(legs[3], strs[3]); b.connect(legs[2], strs[3])
    if n_str == 0:
        tree = [[seat, legs[0], legs[1]], legs[2], legs[3]] if b.rng.random() < 0.5 else [seat, *legs]
    elif n_str == 2:
        tree = [[legs[0], legs[3], strs[0]], [legs[1], legs[2], strs[1]], seat]
    else:
        tree = [[[legs[0], legs[3], strs[0]], [legs[1], legs[2], strs[1]], strs[2], strs[3]], seat]
    return tree, {"height": H, "leg_style": style, "stretchers": n_str, "round_seat": round_seat}


def _chair(b: _Builder) -> tuple[list, dict]:
    """Chair: seat, two front legs, two rear legs that rise into back posts, back slats, stretchers."""
    h = b.u(0.42, 0.47)
    w, d = b.u(0.38, 0.48), b.u(0.36, 0.46)
    t = b.u(0.018, 0.025)
    a = b.u(0.030, 0.042)
    hb = b.u(0.32, 0.48)
    style = str(b.rng.choice(["square", "round", "taper"]))
    seat = b.add("seat", b.proto("box", w, d, t), _T((0, 0, h - t / 2)))
    inset = b.u(0.005, 0.025)
    x = w / 2 - a / 2 - inset
    yf = -(d / 2 - a / 2 - inset)
    yr = d / 2 + a / 2
    fkey = _leg_proto(b, h - t, style, a)
    front = [b.add(f"front_leg_{k}", fkey, _T((sx * x, yf, (h - t) / 2))) for k, sx in enumerate((-1, 1))]
    rkey = b.proto("box", a, a, h + hb) if style != "round" else b.proto("cyl", a / 2, h + hb, 24)
    rear = [b.add(f"rear_leg_{k}", rkey, _T((sx * x, yr, (h + hb) / 2))) for k, sx in enumerate((-1, 1))]
    b.connect(seat, *front, *rear)
    # back: n identical horizontal slats (boards) between the posts
    n_sl = int(b.rng.integers(1, 4))
    sl_h = b.u(0.05, 0.12) if n_sl > 1 else b.u(0.10, 0.20)
    sl_t = b.u(0.016, 0.022)
    sl_len = 2 * x - a + 2 * EMBED
    skey = b.proto("box", sl_len, sl_t, sl_h)
    top = h + hb - sl_h / 2 - b.u(0.0, 0.03)
    gap = b.u(0.02, 0.06)
    slats = []
    for k in range(n_sl):
        z = top - k * (sl_h + gap)
        if z - sl_h / 2 < h + 0.05:
            break
        slats.append(b.add(f"back_slat_{k}", skey, _T((0, yr, z))))
        b.connect(slats[-1], *rear)
    # side stretchers (identical pair), optional front stretcher
    s = b.u(0.025, 0.03)
    zs = b.u(0.12, 0.22)
    a_at = a * (0.7 + 0.3 * zs / (h - t)) if style == "taper" else a
    rnd = style == "round"
    k1, r1 = _stick_proto(b, yr - yf - (a + a_at) / 2 + 2 * EMBED, s, rnd, "y")
    y_mid = (yr + yf) / 2 + (a_at - a) / 4
    sides = [b.add(f"side_stretcher_{k}", k1, _T((sx * x, y_mid, zs), r1)) for k, sx in enumerate((-1, 1))]
    b.connect(sides[0], front[0], rear[0]); b.connect(sides[1], front[1], rear[1])
    extra = []
    if b.rng.random() < 0.5:
        k2, r2 = _stick_proto(b, 2 * x - a_at + 2 * EMBED, s, rnd, "x")
        extra.append(b.add("front_stretcher", k2, _T((0, yf, zs + s * 1.3), r2)))
        b.connect(extra[0], *front)
    if extra and b.rng.random() < 0.5:  # front frame (legs + front stretcher), back frame, then join
        tree = [[rear[0], rear[1], *slats], [front[0], front[1], *extra], *sides, seat]
    elif extra:
        tree = [[[rear[0], rear[1], *slats], seat], [front[0], front[1], *extra, *sides]]
    else:  # without a front stretcher the front legs only meet through the seat and the side stretchers
        tree = [[[rear[0], rear[1], *slats], seat], front[0], front[1], *sides]
    return tree, {"seat_height": h, "leg_style": style, "back_slats": len(slats)}


def _table(b: _Builder) -> tuple[list, dict]:
    """Table: a top, four legs, aprons in identical pairs (a ring of four for a square or round top)."""
    H = b.u(0.70, 0.76)
    t = b.u(0.02, 0.025)
    a = b.u(0.035, 0.045)
    style = str(b.rng.choice(["square", "round", "taper", "ctaper"]))
    round_top = b.rng.random() < 0.25
    if round_top:
        R = b.u(0.35, 0.50)
        top = b.add("top", b.proto("cyl", R, t, 64), _T((0, 0, H - t / 2)))
        hx = hy = R * b.u(0.40, 0.52, 0.01)
    else:
        L, W = b.u(0.80, 1.50), b.u(0.60, 0.90)
        top = b.add("top", b.proto("box", L, W, t), _T((0, 0, H - t / 2)))
        ov = b.u(0.03, 0.10)
        hx, hy = L / 2 - a / 2 - ov, W / 2 - a / 2 - ov
    lh = H - t
    lkey = _leg_proto(b, lh, style, a)
    corners = [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]
    legs = [b.add(f"leg_{k}", lkey, _T((x, y, lh / 2), (0, 0, 90 * k))) for k, (x, y) in enumerate(corners)]
    b.connect(top, *legs)
    ah, at = b.u(0.06, 0.10), b.u(0.018, 0.022)
    za = lh - ah / 2
    aprons = []
    if b.rng.random() < 0.8:
        e = min(EMBED, a / 2 - at / 2 - 0.002)  # the two aprons' tenons must not meet inside the leg
        kx = b.proto("box", 2 * hx - a + 2 * e, at, ah)
        ky = b.proto("box", 2 * hy - a + 2 * e, at, ah)
        for k, y in enumerate((-hy, hy)):
            aprons.append(b.add(f"long_apron_{k}", kx, _T((0, y, za))))
        for k, x in enumerate((-hx, hx)):
            aprons.append(b.add(f"short_apron_{k}", ky, _T((x, 0, za), (0, 0, 90))))
        b.connect(aprons[0], legs[0], legs[1], top); b.connect(aprons[1], legs[2], legs[3], top)
        b.connect(aprons[2], legs[0], legs[3], top); b.connect(aprons[3], legs[1], legs[2], top)
    if aprons and b.rng.random() < 0.6:
        tree = [[legs[0], legs[3], aprons[2]], [legs[1], legs[2], aprons[3]], aprons[0], aprons[1], top]
    elif aprons:
        tree = [[[legs[0], legs[1], aprons[0]], [legs[3], legs[2], aprons[1]], aprons[2], aprons[3]], top]
    else:
        tree = [[top, legs[0], legs[1]], legs[2], legs[3]]
    return tree, {"height": H, "leg_style": style, "round_top": round_top, "aprons": len(aprons)}


def _bench(b: _Builder) -> tuple[list, dict]:
    """Bench: identical seat slats on two side frames (two legs and a crossbar each), optional long stretcher."""
    L, D, H = b.u(0.80, 1.40), b.u(0.28, 0.40), b.u(0.40, 0.47)
    ts = b.u(0.02, 0.025)
    n = int(b.rng.integers(1, 5))
    gap = b.u(0.008, 0.02) if n > 1 else 0.0
    sw = (D - gap * (n - 1)) / n
    skey = b.proto("box", L, sw, ts)
    slats = [b.add(f"seat_slat_{k}", skey, _T((0, -D / 2 + sw / 2 + k * (sw + gap), H - ts / 2))) for k in range(n)]
    a = b.u(0.035, 0.045)
    style = str(b.rng.choice(["square", "round", "taper"]))
    lh = H - ts
    lkey = _leg_proto(b, lh, style, a)
    xl = L / 2 - a / 2 - b.u(0.04, 0.12)
    yl = D / 2 - a / 2 - b.u(0.0, 0.02)
    legs = [b.add(f"leg_{k}", lkey, _T((sx * xl, sy * yl, lh / 2), (0, 0, 90 * k)))
            for k, (sx, sy) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)])]
    ch, cs = b.u(0.05, 0.07), b.u(0.025, 0.03)
    ckey = b.proto("box", 2 * yl - a + 2 * EMBED, cs, ch)
    cross = [b.add(f"crossbar_{k}", ckey, _T((sx * xl, 0, lh - ch / 2), (0, 0, 90))) for k, sx in enumerate((-1, 1))]
    b.connect(cross[0], legs[0], legs[1], *slats); b.connect(cross[1], legs[2], legs[3], *slats)
    for k, s_ in enumerate(slats):  # a slat also rests on the leg tops it covers
        ys = -D / 2 + sw / 2 + k * (sw + gap)
        b.connect(s_, *[lg for lg, sy in zip(legs, (-1, 1, -1, 1)) if abs(ys - sy * yl) < sw / 2 + a / 2 - 1e-4])
    extra = []
    if b.rng.random() < 0.5:
        s = b.u(0.025, 0.03)
        zk = lh * 0.3
        a_at = a * (0.7 + 0.3 * zk / lh) if style == "taper" else a
        kk, rk = _stick_proto(b, 2 * xl - a_at + 2 * EMBED, s, style == "round", "x")
        extra = [b.add(f"long_stretcher_{k}", kk, _T((0, sy * yl, zk), rk)) for k, sy in enumerate((-1, 1))]
        b.connect(extra[0], legs[0], legs[2]); b.connect(extra[1], legs[1], legs[3])
    frames = [[legs[0], legs[1], cross[0]], [legs[2], legs[3], cross[1]]]
    tree = [[*frames, *extra], *slats] if extra else [*frames, *slats]
    return tree, {"length": L, "slats": n, "leg_style": style}


def _shelf(b: _Builder) -> tuple[list, dict]:
    """VARIERA-like open shelf: two side panels and identical shelf boards (plus an optional back rail)."""
    W, D, Hh = b.u(0.35, 0.80), b.u(0.20, 0.35), b.u(0.30, 0.90)
    t = b.u(0.016, 0.02)
    sides = [b.add(f"side_{k}", b.proto("box", t, D, Hh), _T((sx * (W / 2 - t / 2), 0, Hh / 2)))
             for k, sx in enumerate((-1, 1))]
    n = int(np.clip(np.clip(round(Hh / 0.25), 2, 4) + int(b.rng.integers(0, 2)), 2, 4))  # taller: more boards
    ts = b.u(0.016, 0.02)
    bl = W - 2 * t + 2 * EMBED
    skey = b.proto("box", bl, D - b.u(0.004, 0.02), ts)
    z0 = b.u(0.02, 0.08)
    z1 = Hh - ts / 2 - b.u(0.004, 0.05)
    zs = np.linspace(z0 + ts / 2, z1, n)
    shelves = [b.add(f"shelf_{k}", skey, _T((0, 0, float(z)))) for k, z in enumerate(zs)]
    for s in shelves:
        b.connect(s, *sides)
    extra = []
    if b.rng.random() < 0.4:
        r = b.u(0.025, 0.03)
        kk, rk = _stick_proto(b, W - 2 * t + 2 * EMBED, r, True, "x")
        extra.append(b.add("back_rail", kk, _T((0, D / 2 - r / 2 - 0.002, float(zs[0] + zs[1]) / 2), rk)))
        b.connect(extra[0], *sides)
    if b.rng.random() < 0.5:
        tree = [[sides[0], *shelves, *extra], sides[1]]
    else:
        tree = [[sides[0], shelves[0], shelves[-1]], *shelves[1:-1], *extra, sides[1]]
    return tree, {"width": W, "height": Hh, "shelves": n}


def _box(b: _Builder) -> tuple[list, dict]:
    """KNAGGLIG-like box: two end panels, side slats nailed across their edges, a bottom of slats."""
    L, W, H = b.u(0.23, 0.46), b.u(0.23, 0.31), b.u(0.15, 0.25)
    t = b.u(0.015, 0.02)
    ekey = b.proto("box", t, W, H)
    ends = [b.add(f"end_{k}", ekey, _T((sx * (L / 2 - t / 2), 0, H / 2))) for k, sx in enumerate((-1, 1))]
    n = int(b.rng.integers(1, 4))
    ts = b.u(0.012, 0.016)
    gap = b.u(0.01, 0.03) if n > 1 else 0.0
    hs = (H - gap * (n - 1)) / n
    skey = b.proto("box", L, ts, hs)
    side_slats: list[list[int]] = [[], []]
    for k, sy in enumerate((-1, 1)):
        for j in range(n):
            z = H - hs / 2 - j * (hs + gap)
            side_slats[k].append(b.add(f"side_slat_{k}_{j}", skey, _T((0, sy * (W / 2 + ts / 2), z))))
            b.connect(side_slats[k][-1], *ends)
    nb = int(b.rng.integers(1, 4))
    tb = b.u(0.012, 0.016)
    bgap = b.u(0.005, 0.02) if nb > 1 else 0.0
    bw = (W - 0.002 - bgap * (nb - 1)) / nb  # 1 mm clear of the side slats: no coplanar faces
    bkey = b.proto("box", L - 2 * t + 2 * EMBED, bw, tb)
    bottom = [b.add(f"bottom_{k}", bkey, _T((0, -W / 2 + 0.001 + bw / 2 + k * (bw + bgap), tb / 2 + 0.004))) for k in range(nb)]
    for bb in bottom:
        b.connect(bb, *ends)
    if b.rng.random() < 0.5:
        tree = [[ends[0], ends[1], *bottom], *side_slats[0], *side_slats[1]]
    else:
        tree = [[[ends[0], *side_slats[0], ends[1]], *bottom], *side_slats[1]]
    return tree, {"length": L, "side_slats": n, "bottom_slats": nb}


_BUILDERS: dict[str, Callable[[_Builder], tuple[list, dict]]] = {
    "chair": _chair, "stool": _stool, "table": _table, "bench": _bench, "shelf": _shelf, "box": _box,
}


def _relabel(b: _Builder, tree: list) -> list:
    """Renumber parts in manual order (the tree's leaf order), so part ids read like a parts list."""
    order = _flat(tree)
    new_of = {old: new for new, old in enumerate(order)}
    b.names = [b.names[i] for i in order]
    b.keys = [b.keys[i] for i in order]
    b.poses = [b.poses[i] for i in order]
    b.connections = [(min(new_of[x], new_of[y]), max(new_of[x], new_of[y])) for x, y in b.connections]

    def re(n):
        return [re(c) for c in n] if isinstance(n, list) else new_of[n]

    return re(tree)


def generate_item(family: str, seed: int) -> Item:
    """One random item of `family` (see FAMILIES); the same (family, seed) gives the same item. A name of
    FIXED_ITEMS with seed 0 gives that fixed item."""
    if family in FIXED_ITEMS:
        if int(seed) != 0:
            raise ValueError(f"{family!r} is a fixed item: its only seed is 0")
        return FIXED_ITEMS[family]()
    if family not in _BUILDERS:
        raise ValueError(f"unknown family {family!r}; choose from {FAMILIES}")
    fam_ix = FAMILIES.index(family)
    b = _Builder(np.random.default_rng([int(seed), fam_ix, 7283]))
    tree, meta = _BUILDERS[family](b)
    tree = _relabel(b, tree)
    meta = {"generator": "m2s_ros.core.furniture.generator", "seed": int(seed), **meta}
    return b.build(f"{family}_{int(seed):05d}", family, tree, meta)


def demo_stool(stretchers: bool = False) -> Item:
    """The fixed FLISAT-like demo stool: a 0.34 x 0.34 x 0.022 m seat on four 35 mm legs, 0.45 m high.

    Without stretchers: 5 parts, tree `[[0, 1, 2], 3, 4]` (seat with two legs, then the other two legs).
    With stretchers: 7 parts, tree `[[1, 4, 5], [2, 3, 6], 0]` (two side frames, then the seat).
    """
    b = _Builder(np.random.default_rng(0))
    H, t, a, sx = 0.45, 0.022, 0.035, 0.34
    seat = b.add("seat", b.proto("box", sx, sx, t), _T((0, 0, H - t / 2)))
    half = sx / 2 - a / 2 - 0.025
    lh = H - t
    lkey = b.proto("box", a, a, lh)
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    legs = [b.add(f"leg_{k}", lkey, _T((x, y, lh / 2))) for k, (x, y) in enumerate(corners)]
    b.connect(seat, *legs)
    if not stretchers:
        tree = [[seat, legs[0], legs[1]], legs[2], legs[3]]
    else:
        # legs were added as ids 1..4 at corners 0..3; frames are (leg 1, leg 4) at x = -half and (2, 3) at +half
        k1, r1 = _stick_proto(b, 2 * half - a + 2 * EMBED, 0.028, False, "y")
        s0 = b.add("stretcher_0", k1, _T((-half, 0, 0.15), r1))
        s1 = b.add("stretcher_1", k1, _T((half, 0, 0.15), r1))
        b.connect(s0, legs[0], legs[3]); b.connect(s1, legs[1], legs[2])
        tree = [[legs[0], legs[3], s0], [legs[1], legs[2], s1], seat]
    return b.build("demo_stool" + ("_stretchers" if stretchers else ""), "stool", tree,
                   {"generator": "demo_stool", "stretchers": stretchers})


# ------------------------------------------------------------------------------------------ the paper's real items
# Fixed builders for the real-world items of Manual2Skill's Table IV, at the real products' sizes (docs/items.md).

def variera_shelf() -> Item:
    """VARIERA-like shelf insert (IKEA VARIERA, 32 x 28 x 16 cm): a 0.32 x 0.28 m top board on two side boards,
    0.16 m high, 16 mm boards. Tree `[0, 1, 2]`: the top with both sides in one step."""
    b = _Builder(np.random.default_rng(0))
    W, D, H, t = 0.32, 0.28, 0.16, 0.016
    top = b.add("top", b.proto("box", W, D, t), _T((0, 0, H - t / 2)))
    skey = b.proto("box", t, D, H - t)
    sides = [b.add(f"side_{k}", skey, _T((sx * (W / 2 - t / 2), 0, (H - t) / 2))) for k, sx in enumerate((-1, 1))]
    b.connect(top, *sides)
    return b.build("variera_shelf", "shelf", [top, *sides],
                   {"generator": "variera_shelf", "real_product": "IKEA VARIERA shelf insert", "size_m": [W, D, H]})


def knagglig_box() -> Item:
    """KNAGGLIG-like box (IKEA KNAGGLIG, 46 x 31 x 25 cm, pine): a bottom board between two end panels, two side
    slats on each side across the ends' edges. 7 parts; tree `[[0, 1, 2], 3, 4, 5, 6]`: the ends on the bottom,
    then the slats, lower ones first (an upper slat would block the way down to a lower one)."""
    b = _Builder(np.random.default_rng(0))
    L, W, H = 0.46, 0.31, 0.25  # outer size
    t, ts, tb, hs, gap = 0.015, 0.012, 0.012, 0.10, 0.03  # end, slat, bottom thickness; slat height, gap
    # the ends sit between the side slats, 1 mm clear of them: a slat lowered past an end must not rub it
    w_in = W - 2 * ts - 0.002
    bottom = b.add("bottom", b.proto("box", L - 2 * t - 0.002, w_in - 0.002, tb), _T((0, 0, tb / 2)))
    ekey = b.proto("box", t, w_in, H)
    ends = [b.add(f"end_{k}", ekey, _T((sx * (L / 2 - t / 2), 0, H / 2))) for k, sx in enumerate((-1, 1))]
    b.connect(bottom, *ends)
    skey = b.proto("box", L, ts, hs)
    slats = []
    for j, z in enumerate((H - hs / 2 - (hs + gap), H - hs / 2)):  # lower row first
        for k, sy in enumerate((-1, 1)):
            slats.append(b.add(f"side_slat_{k}_{j}", skey, _T((0, sy * (W / 2 - ts / 2), z))))
            b.connect(slats[-1], *ends)
    return b.build("knagglig_box", "box", [[bottom, *ends], *slats],
                   {"generator": "knagglig_box", "real_product": "IKEA KNAGGLIG box", "size_m": [L, W, H]})


SUNDVIK_HEIGHT = 0.56  # m, the real SUNDVIK children's chair (docs/items.md)


def sundvik_chair(height: float = SUNDVIK_HEIGHT) -> Item:
    """The real SUNDVIK chair meshes from IKEA-Manual (`ikea:Chair/sundvik`, 6 parts), turned z up and scaled
    uniformly to the real chair's height, standing on z = 0 centred on the origin. IKEA-Manual's tree and contacts
    are kept; its equivalence ('2,3,4,5') names parts of different shapes (side frame, backrest, two rails), so
    equivalence is ours: the two side frames are one part, and so are the two rails (one mesh per pair)."""
    from .item import load_item

    src = load_item("ikea:Chair/sundvik")
    R = np.eye(4)
    R[:3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # y up -> z up
    meshes = [m.copy().apply_transform(R) for m in src.meshes]
    allv = np.vstack([m.vertices for m in meshes])
    s = height / float(np.ptp(allv[:, 2]))
    centre = np.array([(allv[:, 0].min() + allv[:, 0].max()) / 2, (allv[:, 1].min() + allv[:, 1].max()) / 2,
                       allv[:, 2].min()])
    for m in meshes:
        m.vertices = (np.asarray(m.vertices) - centre) * s
    # The two side frames, and the two rails, are one part each in the real chair; IKEA-Manual's meshes of a pair
    # differ by a few mm (frames 4 mm on average, up to 11 mm; rails 8 mm in length), less than depth noise lets
    # perception tell apart, so it swapped them. Each pair is one mesh, the second a copy of the first moved to
    # the second's place (centre of its bounds).
    for proto, copy in ((2, 1), (4, 5)):
        shift = meshes[copy].bounds.mean(axis=0) - meshes[proto].bounds.mean(axis=0)
        meshes[copy] = meshes[proto].copy()
        meshes[copy].apply_translation(shift)
    return Item(name="sundvik_chair", family="chair", meshes=meshes, assembly_tree=src.assembly_tree,
                equivalence=[0, 1, 1, 3, 4, 4], connections=list(src.connections),
                part_names=["seat", "side_frame_0", "side_frame_1", "backrest", "rail_0", "rail_1"], up_axis="z",
                meta={"generator": "sundvik_chair", "source": "ikea:Chair/sundvik", "scale": s,
                      "real_product": "IKEA SUNDVIK children's chair", "height_m": height})


# `generated:<name>:0` in a job: the fixed items above (the seed must be 0: they have no random variation)
FIXED_ITEMS: dict[str, Callable[[], Item]] = {
    "variera": variera_shelf, "knagglig": knagglig_box, "sundvik": sundvik_chair,
}
