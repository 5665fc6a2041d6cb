"""The robustness corpus (m2s-bench robustness): over 1,000 inputs over every JSON service, issue 14's cases among
them, and the reply classification (ROS-free parts only: the bench itself is a command, not CI)."""
from __future__ import annotations

import json

import pytest

pytest.importorskip("rclpy")

from m2s_ros.core.cell_config import CellConfig  # noqa: E402
from m2s_ros.evaluation.robustness_bench import Canaries, _classify, base_requests, corpus, path_values  # noqa: E402


def test_corpus_covers_every_service_and_issue_14(tmp_path):
    canaries = Canaries.make(tmp_path / "canary")
    bases = base_requests(CellConfig.load(), tmp_path / "stage")
    cases = corpus(bases, path_values(canaries, tmp_path / "stage"))
    assert len(cases) >= 1000
    assert {c.service for c in cases} == set(bases)
    labels = {c.label for c in cases}
    for issue in ("issue:set_scene_1e300", "issue:set_joints_1e300", "issue:set_joints_1e6", "issue:spawn_5mb_id",
                  "issue:snapshot_traversal", "issue:spawn_1e300"):
        assert issue in labels
    assert any(c.label.endswith("=canary_fifo") for c in cases) and any("text:deep_list" == c.label for c in cases)


def test_canaries_see_reads_and_writes(tmp_path):
    c = Canaries.make(tmp_path / "canary")
    assert c.reads() == [] and c.writes() == []
    c.files[0].read_text()
    (c.folder / "new.png").write_bytes(b"x")
    assert str(c.files[0]) in c.reads() and str(c.folder / "new.png") in c.writes()
    c.remove()
    assert not c.folder.exists()


def test_reply_classes():
    assert _classify(json.dumps({"ok": True})) == ("ok", "")
    assert _classify(json.dumps({"ok": False, "error": {"code": "too_deep", "message": "m"}})) == ("refused", "too_deep")
    assert _classify(json.dumps({"ok": False, "error": {"code": "internal", "message": "x"}}))[0] == "unclear"
    assert _classify(json.dumps({"ok": False}))[0] == "unclear"
    assert _classify("not json")[0] == "unclear" and _classify(None)[0] == "unclear"


def test_a_step_done_twice_over_a_faults_runs_is_counted_as_redone(tmp_path):
    from m2s_ros.evaluation.robustness_bench import redone_steps

    def run(name: str, done: list[int]) -> str:
        d = tmp_path / name
        d.mkdir()
        lines = [{"event": "step_end", "index": k, "status": "done"} for k in done]
        lines.insert(0, {"event": "step_end", "index": 2, "status": "failed"})
        (d / "events.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n{not json\n")
        return str(d)

    first, resumed, fresh = run("a", [1]), run("b", [2]), run("c", [1, 2])
    assert redone_steps([first, first, None]) == []  # one run, resumed: nothing twice
    assert redone_steps([first, resumed]) == []
    assert redone_steps([first, fresh]) == [1]  # a fresh run after a fault built step 1 again
