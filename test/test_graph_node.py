"""The manual_planner node in its own process (ROS_DOMAIN_ID 31): plan service, latched graph, PNG drawing."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import yaml

IKEA = Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "ikea_manual"
DOMAIN = 31

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not (IKEA / "main_data.json").exists(), reason="IKEA-Manual data set not present")]


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    pytest.importorskip("rclpy")
    from m2s_ros.core.cell_config import default_config_path
    from m2s_ros.ros.testing import running_cell

    tmp = tmp_path_factory.mktemp("planner")
    cfg = yaml.safe_load(Path(default_config_path()).read_text())
    cfg.setdefault("manual_planner", {}).setdefault("ros__parameters", {}).update(
        {"output_dir": str(tmp / "out"), "datasets": str(IKEA.parent), "backend": "annotated"})
    cfg_path = tmp / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    with running_cell(nodes=["manual_planner"], domain_id=DOMAIN, config=cfg_path, run_dir=tmp / "run") as c:
        c.tmp = tmp
        yield c


def test_plan_publish_and_draw(cell) -> None:
    from sensor_msgs.msg import Image
    from std_msgs.msg import String

    from m2s_ros.core.schemas import validate
    from m2s_ros.ros.framework import QOS_LATCHED

    reply = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "item": "Chair/bekvam_3017"},
                           timeout=60)
    validate(reply, "assembly_graph")
    assert reply["provenance"]["oracle"] is True and reply["provenance"]["backend"] == "annotated"
    assert Path(reply["image"]).read_bytes()[:4] == b"\x89PNG"
    # transient-local: a late subscriber still gets the graph and its drawing
    msg = cell.wait_for_message("/assembly/graph", String, timeout=10, qos=QOS_LATCHED)
    assert msg is not None and json.loads(msg.data)["tree"] == reply["tree"]
    img = cell.wait_for_message("/assembly/graph_image", Image, timeout=10, qos=QOS_LATCHED)
    assert img is not None and img.encoding == "rgb8" and img.width > 100


def test_recorded_backend_and_its_failures(cell) -> None:
    ok = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "item": "ikea:Chair/tobias",
                                                 "backend": "recorded", "publish": False}, timeout=60)
    assert ok["provenance"]["backend"] == "recorded" and ok["tree"] in ([0, 1], [1, 0])
    bad = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "item": "Chair/sjalland",
                                                  "backend": "recorded"}, timeout=60, check=False)
    assert bad["ok"] is False and bad["error"]["code"] == "invalid_tree"
    assert "part 3 appears twice" in bad["error"]["message"]


def test_job_file(cell) -> None:
    job = cell.tmp / "job.yaml"
    job.write_text(yaml.safe_dump({"assembly_executive": {"ros__parameters": {"job": {
        "item": "Table/bjorkudden", "planner": "annotated"}}}}))
    reply = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "job": str(job), "publish": False},
                           timeout=60)
    assert reply["item"] == "Table/bjorkudden" and reply["equivalence"] == [[6, 7]]


def test_clean_errors(cell) -> None:
    r = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "item": "Chair/no_such_chair"},
                       check=False)
    assert r["ok"] is False and r["error"]["code"] == "unknown_item"
    r = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "backend": "annotated"}, check=False)
    assert r["ok"] is False and r["error"]["code"] == "bad_request"
    r = cell.call_json_raw("/manual_planner/plan", "{not json")
    assert r["ok"] is False and r["error"]["code"] == "bad_request"
    if not os.environ.get("OPENAI_API_KEY"):
        r = cell.call_json("/manual_planner/plan", {"schema": "plan_request", "item": "Chair/tobias",
                                                    "backend": "openai"}, check=False)
        assert r["ok"] is False and r["error"]["code"] == "backend_unavailable"
        assert "OPENAI_API_KEY" in r["error"]["message"]
    ok, msg = cell.call_trigger("/manual_planner/health")
    assert ok


def test_item_folder_and_scene_path(cell, tmp_path) -> None:
    from test_graph_planner import _stool_folder

    d = _stool_folder(tmp_path)
    reply = cell.call_json("/manual_planner/plan", {"item": str(d), "backend": "annotated",
                                                    "scene_image": str(d / "manual" / "cover.png"),
                                                    "publish": False}, timeout=60)
    assert reply["tree"] == [[0, 1, 2], 3] and reply["equivalence"] == [[0, 1, 2]]
    assert [s["parts"] for s in reply["steps"]] == [[0, 1, 2], [0, 1, 2, 3]]
    r = cell.call_json("/manual_planner/plan", {"item": str(d), "scene_image": str(tmp_path / "nope.png")},
                       check=False)
    assert r["error"]["code"] == "bad_request" and "cannot read scene image" in r["error"]["message"]
