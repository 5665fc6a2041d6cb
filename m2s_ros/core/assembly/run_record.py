"""The run folder: JSONL events written as the job goes, images, and a final Markdown report."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any


def design_text(entries: list[dict[str, Any]]) -> str:
    """One step's design judgements for a table cell: `p1 3.2 mm / 1.1 deg (world)`, a refused one marked."""
    out = []
    for e in entries:
        err = (f"{e['position_error_mm']:g} mm / {e.get('angle_error_deg', float('nan')):g} deg"
               if "position_error_mm" in e else "not measured")
        mark = {True: "", False: ", refused", None: ", not judged against the design"}[e.get("matches")]
        if e.get("search_tries"):
            mark += f", in at try {e['search_tries']} of the insertion search"
        out.append(f"{e.get('part')} {err} ({e.get('judge')}{mark})")
    return "; ".join(out)


class RunRecord:
    """Append-only record of one assembly run; `state.json` holds what survives a restart (fastened steps)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "steps").mkdir(exist_ok=True)
        self.events_path = self.root / "events.jsonl"

    def event(self, kind: str, **fields: Any) -> dict[str, Any]:
        rec = {"t": round(time.time(), 3), "event": kind, **fields}
        with open(self.events_path, "a") as f:
            f.write(json.dumps(rec, default=str) + "\n")
        return rec

    def events(self) -> list[dict[str, Any]]:
        if not self.events_path.exists():
            return []
        out = []
        for line in self.events_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a crash is skipped, the rest stays readable
        return out

    # -- resumable state ----------------------------------------------------------------------------------------
    def load_state(self) -> dict[str, Any]:
        p = self.root / "state.json"
        return json.loads(p.read_text()) if p.exists() else {}

    def save_state(self, state: dict[str, Any]) -> None:
        tmp = self.root / "state.json.tmp"
        tmp.write_text(json.dumps(state, indent=2, default=str))
        tmp.replace(self.root / "state.json")  # atomic: a crash never leaves half a state

    def path(self, name: str) -> Path:
        return self.root / name

    def copy_in(self, src: Path | str, name: str) -> Path | None:
        src = Path(src)
        if not src.exists():
            return None
        dst = self.root / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        return dst

    def write_report(self, title: str, summary: dict[str, Any], steps: list[dict[str, Any]],
                     images: dict[str, str]) -> Path:
        """report.md: summary, the scene and graph pictures, then each step's manual image beside the cell after it."""
        lines = [f"# {title}", ""]
        for k, v in summary.items():
            lines.append(f"- **{k}**: {v}")
        lines.append("")
        for caption, rel in images.items():
            if (self.root / rel).exists():
                lines += [f"## {caption}", "", f"![{caption}]({rel})", ""]
        lines += ["## Steps", "", "| step | components | status | design error (before capture) | reason | seconds |",
                  "|---|---|---|---|---|---|"]
        for s in steps:
            lines.append(f"| {s.get('index')} | {s.get('components')} | {s.get('status')} | "
                         f"{design_text(s.get('design', []))} | {s.get('reason', '')} | {s.get('seconds', '')} |")
        lines.append("")
        for s in steps:
            lines.append(f"### Step {s.get('index')}: {s.get('status')}")
            pics = [p for p in (s.get("manual_image"), s.get("snapshot")) if p and (self.root / p).exists()]
            if pics:
                lines.append(" ".join(f"![step {s.get('index')}]({p})" for p in pics))
            if s.get("reason"):
                lines.append(f"\nReason: {s['reason']}")
            lines.append("")
        path = self.root / "report.md"
        path.write_text("\n".join(lines))
        return path
