"""The cell's graph cache as the CLI reads it: trusted only from a live `m2s-cell up`, fresh, complete and stable."""
from __future__ import annotations

import json
import os
import time

import pytest

from m2s_ros.ros import graph_cache as gc

DOMAIN = 88

VIEW = {"nodes": ["/cell_sim"], "topics": [["/rosout", ["rcl_interfaces/msg/Log"]]],
        "services": [["/cell_sim/health", ["std_srvs/srv/Trigger"]]], "settled": True}


@pytest.fixture()
def runs(tmp_path, monkeypatch):
    monkeypatch.setattr(gc, "RUNS_DIR", tmp_path)
    return tmp_path


def _write(pid: int, complete: bool = True, age_s: float = 0.0) -> None:
    gc.cell_pid_file(DOMAIN).write_text(str(pid))
    gc.graph_cache_file(DOMAIN).write_text(json.dumps(
        {"pid": pid, "time": time.time() - age_s, "roster": ["/cell_sim"], "complete": complete, "view": VIEW,
         "all": {**VIEW, "nodes": ["/cell_sim", "/m2s_orchestrator_probe"]}}))


def test_a_fresh_complete_cache_of_a_live_cell_is_read(runs):
    _write(os.getpid())
    view = gc.read_graph_cache(DOMAIN)
    assert view is not None and view.nodes == {"/cell_sim"} and view.complete({"/cell_sim"})
    assert gc.read_graph_cache(DOMAIN, show_all=True).nodes == {"/cell_sim", "/m2s_orchestrator_probe"}


@pytest.mark.parametrize("case", ["incomplete", "stale", "dead", "no_pid_file", "garbage"])
def test_an_untrustworthy_cache_is_not_read(runs, case):
    dead = 2 ** 22 + 12345  # above the default pid_max of 4194304: no such process
    _write(dead if case == "dead" else os.getpid(), complete=case != "incomplete",
           age_s=60.0 if case == "stale" else 0.0)
    if case == "no_pid_file":
        gc.cell_pid_file(DOMAIN).unlink()
    if case == "garbage":
        gc.graph_cache_file(DOMAIN).write_text("{not json")
    assert gc.read_graph_cache(DOMAIN) is None


def test_a_view_is_complete_only_with_the_whole_roster():
    view = gc.GraphView.from_json(VIEW)
    assert view.complete({"/cell_sim"}) and view.complete(None)
    assert not view.complete({"/cell_sim", "/motion_planner"})
    assert not gc.GraphView.from_json({**VIEW, "settled": False}).complete(None)
    assert gc.GraphView.from_json(view.to_json()) == view
