"""The path guard (m2s_ros.core.paths): reads only regular files under the read roots, writes only under the write
roots; symlinks and `..` that leave a root are refused, and the refusal names the roots."""
from __future__ import annotations

import os

import pytest

from m2s_ros.core.paths import REPO_ROOT, PathGuard, PathRefused, default_read_roots


@pytest.fixture()
def tree(tmp_path):
    root, out, outside = tmp_path / "root", tmp_path / "out", tmp_path / "outside"
    for d in (root, out, outside):
        d.mkdir()
    (root / "a.obj").write_text("v 0 0 0\n")
    (outside / "secret.txt").write_text("canary")
    (root / "sub").mkdir()
    guard = PathGuard.make([root], [out], max_read_mb=0.001, base=root)
    return guard, root, out, outside


def _refused(fn, *a, **kw) -> PathRefused:
    with pytest.raises(PathRefused) as e:
        fn(*a, **kw)
    return e.value


def test_reads_inside_the_roots(tree):
    guard, root, _out, _outside = tree
    assert guard.check_read(root / "a.obj") == (root / "a.obj").resolve()
    assert guard.check_read("a.obj") == (root / "a.obj").resolve()  # relative: from the base folder
    assert guard.check_read(str(root / "sub" / ".." / "a.obj")) == (root / "a.obj").resolve()
    assert guard.is_readable(root / "a.obj") and not guard.is_readable("/etc/passwd")


def test_outside_reads_are_refused_and_name_the_root(tree):
    guard, root, _out, outside = tree
    e = _refused(guard.check_read, outside / "secret.txt")
    assert e.code == "path_refused" and str(root) in str(e)
    assert _refused(guard.check_read, "../outside/secret.txt").code == "path_refused"
    assert _refused(guard.check_read, "/etc/passwd").code == "path_refused"
    (root / "link.txt").symlink_to(outside / "secret.txt")
    assert _refused(guard.check_read, root / "link.txt").code == "path_refused"  # a symlink out of the root
    (root / "inner.obj").symlink_to(root / "a.obj")
    assert guard.check_read(root / "inner.obj") == (root / "a.obj").resolve()  # a symlink within it is fine


def test_only_regular_files_of_bounded_size(tree):
    guard, root, _out, _outside = tree
    assert _refused(guard.check_read, root / "sub").code == "not_a_file"
    assert _refused(guard.check_read, root / "missing.obj").code == "not_found"
    os.mkfifo(root / "fifo")
    assert _refused(guard.check_read, root / "fifo").code == "not_a_file"  # a FIFO would block the reader
    (root / "big.bin").write_bytes(b"0" * 5000)
    assert _refused(guard.check_read, root / "big.bin").code == "file_too_large"
    dev = PathGuard.make(["/dev"], [])
    assert _refused(dev.check_read, "/dev/zero").code == "not_a_file"
    assert _refused(guard.check_read, "").code == "bad_request"
    assert _refused(guard.check_read, "a\x00b").code == "bad_request"


def test_writes_only_under_the_write_roots(tree):
    guard, root, out, outside = tree
    p = guard.check_write(out / "new" / "snap.png", suffixes=(".png",))
    guard.make_parents(p)
    assert p.parent.is_dir() and p.parent.parent == out.resolve()
    e = _refused(guard.check_write, out / ".." / "outside" / "x.png")
    assert e.code == "path_refused" and str(out) in str(e)
    assert not (outside / "x.png").exists()
    assert _refused(guard.check_write, "../../x.png").code == "path_refused"
    assert _refused(guard.check_write, out / "x.txt", suffixes=(".png",)).code == "bad_request"
    (out / "dir.png").mkdir()
    assert _refused(guard.check_write, out / "dir.png").code == "not_a_file"
    (out / "esc.png").symlink_to(outside / "victim.png")
    assert _refused(guard.check_write, out / "esc.png").code == "path_refused"  # a symlink out of the root
    assert _refused(guard.check_write, out).code == "path_refused"  # the root itself is not a file


def test_params_replace_or_extend_the_defaults(tmp_path):
    g = PathGuard.from_params({})
    assert g.read_roots[: len(default_read_roots())] == tuple(r.resolve() for r in default_read_roots())
    assert not g.is_readable("/etc/passwd")
    g2 = PathGuard.from_params({"read_roots": [str(tmp_path)], "write_roots": [str(tmp_path / "w")],
                                "max_read_mb": 1}, extra_read=[tmp_path / "x"])
    assert g2.read_roots == (tmp_path.resolve(), (tmp_path / "x").resolve(), (tmp_path / "w").resolve())
    assert g2.write_roots == ((tmp_path / "w").resolve(),) and g2.max_read_bytes == 2**20
    g3 = g2.with_read_roots(tmp_path / "y")
    assert (tmp_path / "y").resolve() in g3.read_roots


def test_by_default_writes_go_only_under_the_run_root_and_the_system_temp_folder_is_no_root():
    g = PathGuard.from_params({})
    assert g.write_roots == ((REPO_ROOT / "runs").resolve(),)
    e = _refused(g.check_write, "/tmp/m2s_snapshot.png", suffixes=(".png",))
    assert e.code == "path_refused" and "runs" in str(e)
    assert not g.is_readable("/tmp")
    assert g.check_write(REPO_ROOT / "runs" / "x" / "a.png", suffixes=(".png",))


def test_missing_ok_leaves_not_found_to_the_caller(tree):
    guard, root, _out, outside = tree
    assert guard.check_read(root / "nope.obj", missing_ok=True) == (root / "nope.obj").resolve()
    assert str(guard.check_read("/no/such.obj", missing_ok=True)) == "/no/such.obj"  # nothing there to read
    assert _refused(guard.check_read, outside / "secret.txt", missing_ok=True).code == "path_refused"
    assert _refused(guard.check_read, "/no/such.obj").code == "not_found"
