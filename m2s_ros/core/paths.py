"""Confined file access: a node reads only under its read roots and writes only under its write roots. ROS-free.

A path from a request is resolved (symlinks followed, `..` collapsed, relative paths taken from the repository root,
where the orchestrator runs the nodes) and must then lie under one of the roots; a read must name a regular file
(not a FIFO, a device or a folder) no larger than the size limit. A refusal is an `InvalidInput` whose code says why
(`path_refused`, `not_found`, `not_a_file`, `file_too_large`) and whose message names the roots.

    guard = PathGuard.from_params(node_params)
    mesh = guard.check_read(request["mesh"])           # -> resolved Path, or raises
    out = guard.check_write(request["path"], suffixes=(".png",))

Roots come from the node's parameters: `read_roots` / `write_roots` (lists; replace the defaults), `extra_read_roots`
(added), `max_read_mb`. Defaults: reads under the repository's data/ assets/ config/ runs/, the package's assets and
../shared/datasets; writes under runs/ only. The system temp folder is no root: tools stage files under runs/ (the
test suite's conftest puts its temp folders there too). A deployment that wants less lists its roots.
"""
from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from m2s_ros.core.validate import InvalidInput

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_MAX_READ_MB = 256.0


class PathRefused(InvalidInput):
    """A path outside the roots, or not a readable regular file."""

    code = "path_refused"


def datasets_root(given: str | os.PathLike[str] | None = None) -> Path:
    """The folder of the data sets (IKEA-Manual, recorded VLM replies): `given` (a node parameter, a command-line
    option), else the environment's M2S_DATASETS, else `shared/datasets` beside the repository
    (shared/datasets/README.md). A relative path is taken from the repository root, where the orchestrator runs the
    nodes, whatever the working folder."""
    raw = os.fspath(given) if given else os.environ.get("M2S_DATASETS", "")
    if not raw:
        return REPO_ROOT.parent / "shared" / "datasets"
    p = Path(os.path.expanduser(raw))
    return p if p.is_absolute() else REPO_ROOT / p


def default_read_roots() -> list[Path]:
    return [REPO_ROOT / "data", REPO_ROOT / "assets", REPO_ROOT / "config", REPO_ROOT / "runs",
            REPO_ROOT / "m2s_ros" / "assets", REPO_ROOT / "m2s_ros" / "prompts", datasets_root()]


def default_write_roots() -> list[Path]:
    return [REPO_ROOT / "runs"]


def _resolve(path: str | os.PathLike[str], base: Path) -> Path:
    p = Path(os.path.expanduser(os.fspath(path)))
    if not p.is_absolute():
        p = base / p
    return p.resolve(strict=False)


def _under(p: Path, root: Path) -> bool:
    return p == root or root in p.parents


@dataclass(frozen=True)
class PathGuard:
    """Read and write roots (resolved) and the largest file a read may open."""

    read_roots: tuple[Path, ...]
    write_roots: tuple[Path, ...]
    max_read_bytes: int = int(DEFAULT_MAX_READ_MB * 2**20)
    base: Path = REPO_ROOT

    @staticmethod
    def make(read_roots: Iterable[str | os.PathLike[str]] | None = None,
             write_roots: Iterable[str | os.PathLike[str]] | None = None,
             max_read_mb: float = DEFAULT_MAX_READ_MB, base: Path = REPO_ROOT) -> "PathGuard":
        reads = default_read_roots() if read_roots is None else list(read_roots)
        writes = default_write_roots() if write_roots is None else list(write_roots)
        # a write root is readable too (a node reads back what it wrote)
        rr = tuple(dict.fromkeys(_resolve(r, base) for r in [*reads, *writes]))
        wr = tuple(dict.fromkeys(_resolve(r, base) for r in writes))
        return PathGuard(rr, wr, int(float(max_read_mb) * 2**20), base)

    @staticmethod
    def from_params(params: dict[str, Any], extra_read: Sequence[str | os.PathLike[str]] = (),
                    extra_write: Sequence[str | os.PathLike[str]] = ()) -> "PathGuard":
        """From a node's params: `read_roots`, `write_roots` (replace the defaults), `extra_read_roots`,
        `max_read_mb`; `extra_read` / `extra_write` are folders the node itself is configured with."""
        reads = params.get("read_roots")
        writes = params.get("write_roots")
        reads = list(default_read_roots() if not reads else [str(r) for r in reads])
        reads += [str(r) for r in params.get("extra_read_roots") or []] + [str(r) for r in extra_read]
        writes = list(default_write_roots() if not writes else [str(r) for r in writes]) + [str(r) for r in extra_write]
        return PathGuard.make(reads, writes, float(params.get("max_read_mb", DEFAULT_MAX_READ_MB)))

    def with_read_roots(self, *roots: str | os.PathLike[str]) -> "PathGuard":
        extra = tuple(_resolve(r, self.base) for r in roots)
        return PathGuard(tuple(dict.fromkeys(self.read_roots + extra)), self.write_roots, self.max_read_bytes, self.base)

    def _roots_text(self, roots: tuple[Path, ...]) -> str:
        return ", ".join(str(r) for r in roots) or "(none)"

    def resolve(self, path: str | os.PathLike[str]) -> Path:
        if not isinstance(path, (str, os.PathLike)) or not os.fspath(path):
            raise PathRefused("empty or non-string path", "bad_request")
        text = os.fspath(path)
        if "\x00" in text or len(text) > 4096:
            raise PathRefused("path holds a NUL byte or is over 4096 characters", "bad_request")
        return _resolve(text, self.base)

    def check_read(self, path: str | os.PathLike[str], what: str = "file", missing_ok: bool = False) -> Path:
        """The resolved path of a regular file under a read root, at most max_read_bytes; raises PathRefused.
        `missing_ok`: a path that does not exist is returned (the caller reports it its own way: nothing is there to
        read). A missing path is `not_found` wherever it points, so callers keep their "not found" replies."""
        p = self.resolve(path)
        try:
            st = os.stat(p)  # follows symlinks: `p` is already resolved, so this is the file itself
        except FileNotFoundError:
            if missing_ok:
                return p
            raise PathRefused(f"{what} {path} not found", "not_found") from None
        except OSError as e:
            raise PathRefused(f"{what} {path}: {e.strerror}", "not_found") from e
        if not any(_under(p, r) for r in self.read_roots):
            raise PathRefused(f"{what} {path} resolves to {p}, outside the read roots ({self._roots_text(self.read_roots)})")
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
            raise PathRefused(f"{what} {path} is {kind}", "not_a_file")
        if st.st_size > self.max_read_bytes:
            raise PathRefused(f"{what} {path} is {st.st_size / 2**20:.1f} MB, over the limit of "
                              f"{self.max_read_bytes / 2**20:.0f} MB", "file_too_large")
        return p

    def check_read_dir(self, path: str | os.PathLike[str], what: str = "folder") -> Path:
        """The resolved path of an existing folder under a read root; raises PathRefused."""
        p = self.resolve(path)
        if not any(_under(p, r) for r in self.read_roots):
            raise PathRefused(f"{what} {path} resolves to {p}, outside the read roots ({self._roots_text(self.read_roots)})")
        if not p.exists():
            raise PathRefused(f"{what} {path} not found", "not_found")
        if not p.is_dir():
            raise PathRefused(f"{what} {path} is not a folder", "not_a_file")
        return p

    def is_readable(self, path: str | os.PathLike[str]) -> bool:
        try:
            self.check_read(path)
            return True
        except PathRefused:
            return False

    def check_write(self, path: str | os.PathLike[str], suffixes: Sequence[str] = (), what: str = "file") -> Path:
        """The resolved path to write under a write root: not an existing folder or non-regular file, with one of
        `suffixes` (when given); its missing parent folders (created by the caller) are under the root too."""
        p = self.resolve(path)
        root = next((r for r in self.write_roots if _under(p, r) and p != r), None)
        if root is None:
            raise PathRefused(f"{what} {path} resolves to {p}, outside the write roots "
                              f"({self._roots_text(self.write_roots)})")
        if suffixes and p.suffix.lower() not in {s.lower() for s in suffixes}:
            raise PathRefused(f"{what} {path}: the name must end in {' or '.join(suffixes)}", "bad_request")
        if p.exists() and not p.is_file():
            raise PathRefused(f"{what} {path} exists and is not a regular file", "not_a_file")
        return p

    def make_parents(self, p: Path) -> None:
        """Create the missing parents of a path from check_write (inside its root only)."""
        root = next((r for r in self.write_roots if _under(p, r) and p != r), None)
        if root is None:
            raise PathRefused(f"{p} is outside the write roots ({self._roots_text(self.write_roots)})")
        p.parent.mkdir(parents=True, exist_ok=True)  # `p` is resolved and under `root`: so are its parents
