"""The two-stage planner and its backends: the openai backend against a real chat-completions server on
loopback (timeouts, 429, 500, invalid trees and the re-ask loop), the recorded and annotated backends on all 102
IKEA-Manual items, and the graph JSON against msg_schemas/assembly_graph.json."""
from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from m2s_ros.core.graph.data import load_ikea, load_item
from m2s_ros.core.graph.planner import (BackendError, ManualPlanner, OpenAIBackend, PlanInputs, PlannerConfig,
                                        PlannerError, failure_json, load_prompt, make_backend, plan_ikea_item)
from m2s_ros.core.graph.set_of_marks import png_bytes
from m2s_ros.core.graph.tree import canonical
from m2s_ros.core.schemas import validate

from test_graph_parse import TREE_FAILURES

DATASETS = Path(__file__).resolve().parents[1].parent / "shared" / "datasets"
IKEA = DATASETS / "ikea_manual"
RECORDED = DATASETS / "manual2skill_gpt4o"
have_data = pytest.mark.skipif(not (IKEA / "main_data.json").exists(), reason="IKEA-Manual data set not present")

ITEM = "Chair/bekvam_3017"   # 8 parts, recorded tree valid


class ChatServer:
    """A chat-completions endpoint on loopback that answers from a script.

    Script entries: ("ok", text), ("status", code) or ("sleep", seconds) (then answers the next entry late).
    """

    def __init__(self) -> None:
        self.script: list[tuple[str, Any]] = []
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a: Any) -> None:  # keep test output quiet
                pass

            def do_POST(self) -> None:  # noqa: N802 - http.server API
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.requests.append(body)
                    server.headers.append({k.lower(): v for k, v in self.headers.items()})
                    kind, arg = server.script.pop(0) if server.script else ("status", 599)
                    if kind == "sleep":
                        delay = arg
                        kind, arg = server.script.pop(0)
                    else:
                        delay = 0.0
                if delay:
                    time.sleep(delay)
                if kind == "ok":
                    payload = {"id": "chatcmpl-test", "object": "chat.completion", "created": 0,
                               "model": body["model"],
                               "choices": [{"index": 0, "finish_reason": "stop",
                                            "message": {"role": "assistant", "content": arg}}],
                               "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}}
                    code = 200
                else:
                    payload = {"error": {"message": f"scripted {arg}", "type": "test", "code": str(arg)}}
                    code = int(arg)
                data = json.dumps(payload).encode()
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server():
    s = ChatServer()
    yield s
    s.close()


@pytest.fixture
def key(monkeypatch):
    monkeypatch.setenv("M2S_TEST_KEY", "test-key-123")
    return "M2S_TEST_KEY"


def backend(server: ChatServer, key: str, **kw: Any) -> OpenAIBackend:
    kw.setdefault("timeout", 5.0)
    return OpenAIBackend(model="test-vlm", base_url=server.base_url, api_key_env=key, backoff=0.01,
                         sleep=lambda s: None, **kw)


def recorded(name: str, ref: str = ITEM) -> str:
    return (RECORDED / ref / name).read_text()


ROLES = json.dumps([{"label": i, "role": f"role {i}", "used": True} for i in range(8)])


def inputs(n: int = 8, ref: str = ITEM) -> PlanInputs:
    img = png_bytes(np.full((8, 8, 3), 200, np.uint8))
    return PlanInputs(item=ref, n_parts=n, scene_image=img, cover_page=img, manual_pages=[img, img],
                      step_images=[img])


def _texts(req: dict[str, Any]) -> str:
    out = []
    for m in req["messages"]:
        c = m["content"]
        out.extend([c] if isinstance(c, str) else [p.get("text", "") for p in c])
    return "\n".join(out)


@have_data
def test_openai_backend_plans_a_recorded_item(server, key) -> None:
    server.script = [("ok", recorded("stage1_output.json")), ("ok", ROLES), ("ok", recorded("stage2_output.txt")),
                     ("ok", recorded("tree.json"))]
    res = ManualPlanner(backend(server, key)).plan(inputs())
    want = json.loads(json.loads(recorded("tree.json")))
    assert canonical(res.tree) == canonical(want)
    assert [r["model"] for r in server.requests] == ["test-vlm"] * 4
    assert all(r["temperature"] == 0 for r in server.requests)
    assert server.headers[0]["authorization"] == "Bearer test-key-123"
    # stage 1: scene + cover as base64 PNG data URLs; roles: all pages; plan: scene + step images
    def n_images(r):
        return sum(1 for m in r["messages"] if isinstance(m["content"], list)
                   for p in m["content"] if p["type"] == "image_url")
    assert [n_images(r) for r in server.requests] == [2, 2, 2, 2]
    url = server.requests[0]["messages"][1]["content"][1]["image_url"]["url"]
    assert url.startswith("data:image/png;base64,iVBOR")
    assert "There are 8 numbered parts, numbered 0 to 7" in _texts(server.requests[0])
    assert "0: side frame" in _texts(server.requests[2])
    j = res.to_json(ITEM)
    validate(json.loads(json.dumps(j)), "assembly_graph")
    p = j["provenance"]
    assert p["backend"] == "openai" and p["oracle"] is False and p["model"] == "test-vlm" and p["attempts"] == 1
    assert [r["stage"] for r in p["raw_replies"]] == ["parts", "roles", "plan", "tree"]
    assert set(p["prompt_hashes"]) >= {"system", "stage1_parts", "stage2_plan", "stage2_tree", "reask_tree"}
    assert j["parts"][0] == {"id": 0, "label": 0, "name": "side frame", "role": "role 0"}
    # no equivalence given: identical Stage I names are the candidate equivalents
    assert p["equivalence_source"] == "stage1_names"
    assert [0, 1] in j["equivalence"] and [3, 6, 7] in j["equivalence"]


@have_data
def test_timeout_429_and_500_are_retried(server, key) -> None:
    server.script = [("sleep", 1.5), ("ok", "late"), ("status", 429), ("status", 500),
                     ("ok", recorded("stage1_output.json")), ("ok", ROLES), ("ok", recorded("stage2_output.txt")),
                     ("ok", recorded("tree.json"))]
    t0 = time.monotonic()
    res = ManualPlanner(backend(server, key, timeout=0.5, retries=4)).plan(inputs())
    assert time.monotonic() - t0 < 10
    assert len(server.requests) == 7  # 3 failed tries (timeout, 429, 500), then 4 stages
    assert res.provenance["raw_replies"][0]["text"].lstrip().startswith("[")


def test_retries_are_bounded_and_reported(server, key) -> None:
    server.script = [("status", 500)] * 3
    b = backend(server, key, retries=2)
    with pytest.raises(PlannerError) as e:
        ManualPlanner(b).plan(inputs())
    assert e.value.code == "backend_error" and "InternalServerError" in str(e.value)
    assert len(server.requests) == 3
    j = failure_json(ITEM, e.value)
    validate(json.loads(json.dumps(j)), "assembly_graph")


def test_client_errors_are_not_retried(server, key) -> None:
    server.script = [("status", 401), ("status", 200)]
    with pytest.raises(BackendError, match="AuthenticationError"):
        from m2s_ros.core.graph.planner import Message, VLMRequest
        backend(server, key).complete(VLMRequest("parts", [Message("user", ["hi"])]))
    assert len(server.requests) == 1


def test_backoff_grows(server, key) -> None:
    waits: list[float] = []
    server.script = [("status", 429), ("status", 429), ("status", 429), ("ok", "[0, 1]")]
    b = OpenAIBackend(model="m", base_url=server.base_url, api_key_env=key, backoff=1.0, retries=3,
                      sleep=waits.append)
    from m2s_ros.core.graph.planner import Message, VLMRequest
    assert b.complete(VLMRequest("tree", [Message("user", ["x"])])) == "[0, 1]"
    assert len(waits) == 3 and waits[0] < waits[1] < waits[2]
    assert 0.75 <= waits[0] <= 1.25 and 3.0 <= waits[2] <= 5.0


def test_key_only_from_the_environment(monkeypatch) -> None:
    monkeypatch.delenv("M2S_NO_SUCH_KEY", raising=False)
    with pytest.raises(BackendError, match="set the environment variable M2S_NO_SUCH_KEY"):
        OpenAIBackend(api_key_env="M2S_NO_SUCH_KEY")


PARTS3 = '[{"name": "leg", "label": 0}, {"name": "leg", "label": 1}, {"name": "seat", "label": 2}]'


def test_invalid_tree_is_sent_back_then_fixed(server, key) -> None:
    server.script = [("ok", PARTS3), ("ok", "[]"), ("ok", "Step 1: legs 0 and 1 to the seat 2."),
                     ("ok", "```json\n[[0, 1], 1]\n```"), ("ok", "[[0, 1], 2]")]
    res = ManualPlanner(backend(server, key)).plan(inputs(3, "Test/stool"))
    assert res.tree == [[0, 1], 2] and res.provenance["attempts"] == 2
    reask = server.requests[-1]["messages"]
    assert reask[-2]["role"] == "assistant" and "[[0, 1], 1]" in reask[-2]["content"]
    assert ("That list is not a valid assembly tree: part 1 appears twice (root[0][1] and root[1]); "
            "parts missing from the tree: [2]") in reask[-1]["content"]
    assert res.provenance["roles_error"].startswith("no role table")


def test_invalid_trees_until_the_limit_fail_with_the_reason(server, key) -> None:
    server.script = [("ok", PARTS3), ("ok", "[]"), ("ok", "a plan"),
                     ("ok", "[[0, 1], 1]"), ("ok", "[[0, 1]]"), ("ok", "I am not sure.")]
    with pytest.raises(PlannerError) as e:
        ManualPlanner(backend(server, key), PlannerConfig(max_attempts=3)).plan(inputs(3, "Test/stool"))
    assert e.value.code == "invalid_tree"
    assert str(e.value) == "no valid assembly tree after 3 answer(s): no bracketed list in the reply"
    assert len(server.requests) == 6
    texts = [_texts(r) for r in server.requests[4:]]
    assert "part 1 appears twice" in texts[0]
    assert "root: node with a single child [[0, 1]] joins nothing; parts missing from the tree: [2]" in texts[1]
    assert [r["stage"] for r in e.value.provenance["raw_replies"]][-3:] == ["tree"] * 3


def test_bad_part_list_is_reasked(server, key) -> None:
    server.script = [("ok", '[{"name": "leg", "label": 0}]'), ("ok", PARTS3), ("ok", "[]"), ("ok", "plan"),
                     ("ok", "[[0, 1], 2]")]
    res = ManualPlanner(backend(server, key)).plan(inputs(3, "Test/stool"))
    assert "That part list cannot be used: part list: labels missing: [1, 2]" in _texts(server.requests[1])
    assert [p["name"] for p in res.parts] == ["leg", "leg", "seat"]


def test_k_samples_vote(server, key) -> None:
    server.script = [("ok", PARTS3), ("ok", "[]"),
                     ("ok", "plan a"), ("ok", "[0, 1, 2]"),
                     ("ok", "plan b"), ("ok", "[[1, 0], 2]"),
                     ("ok", "plan c"), ("ok", "[2, [0, 1]]")]
    res = ManualPlanner(backend(server, key), PlannerConfig(samples=3, sample_temperature=0.6)).plan(
        inputs(3, "Test/stool"))
    assert canonical(res.tree) == canonical([[0, 1], 2])
    assert res.provenance["vote"] == {"valid_samples": 3, "agreeing": 2}
    assert [r["temperature"] for r in server.requests[2:]] == [0.6] * 6


@have_data
def test_recorded_backend_on_all_items() -> None:
    b = make_backend("recorded", datasets=str(DATASETS))
    ok = 0
    for rec in load_ikea(IKEA):
        try:
            res = plan_ikea_item(rec, b)
        except PlannerError as e:
            # the recorded reply is invalid; the re-ask has no recorded answer, so it fails with the reason
            assert e.code == "invalid_tree"
            assert str(e) == f"no valid assembly tree after 1 answer(s): {TREE_FAILURES[rec.ref]}"
            validate(json.loads(json.dumps(failure_json(rec.ref, e))), "assembly_graph")
            continue
        ok += 1
        want = json.loads(json.loads(recorded("tree.json", rec.ref)))
        assert canonical(res.tree) == canonical(want)
        j = res.to_json(rec.ref)
        assert j["provenance"]["backend"] == "recorded" and "recorded GPT-4o" in j["provenance"]["note"]
        validate(json.loads(json.dumps(j)), "assembly_graph")
    assert ok == 102 - len(TREE_FAILURES)


@have_data
def test_annotated_backend_is_an_oracle_and_says_so() -> None:
    b = make_backend("annotated")
    for rec in load_ikea(IKEA):
        j = plan_ikea_item(rec, b).to_json(rec.ref)
        assert canonical(j["tree"]) == canonical(rec.tree)
        assert j["provenance"]["oracle"] is True and j["provenance"]["note"].startswith("oracle")
        validate(json.loads(json.dumps(j)), "assembly_graph")


@have_data
def test_graph_json_for_an_item() -> None:
    rec = load_item("ikea:Table/bjorkudden", IKEA)
    j = plan_ikea_item(rec, make_backend("annotated")).to_json(rec.ref)
    assert j["equivalence"] == [[6, 7]]
    assert j["steps"][-1]["parts"] == list(range(9))
    assert j["parallel_groups"][0] == [0, 1]  # the two first joins are independent
    assert all("mesh" in p for p in j["parts"])


def test_prompts_ship_as_package_data() -> None:
    for name in ("system", "stage1_parts", "stage1_roles", "stage2_plan", "stage2_tree", "reask_tree",
                 "reask_parts"):
        assert len(load_prompt(name)) > 100
    assert "$plan" in load_prompt("stage2_tree") and "Plan:" in load_prompt("stage2_plan")


def test_unknown_backend() -> None:
    with pytest.raises(ValueError, match="unknown backend 'x'"):
        make_backend("x")


@have_data
def test_rejected_part_list_keeps_the_readable_names() -> None:
    # the recorded Stage I reply for OLIVBLAD misses label 12; the re-ask has no recorded answer
    rec = load_item("Misc/olivblad", IKEA)
    b = make_backend("recorded", datasets=str(DATASETS))
    with pytest.raises(PlannerError) as e:  # its recorded tree misses part 12 as well
        plan_ikea_item(rec, b)
    prov = e.value.provenance
    assert prov["parts_error"] == "part list: labels missing: [12]"
    from m2s_ros.core.graph.planner import _lenient_parts
    parts = _lenient_parts(recorded("stage1_output.json", "Misc/olivblad"), 13)
    assert parts[0].name == "long leg" and parts[12].name == "part 12"


def test_null_content_reads_as_empty(server, key) -> None:
    from m2s_ros.core.graph.planner import Message, VLMRequest

    server.script = [("ok", None)]
    b = backend(server, key)
    assert b.complete(VLMRequest("tree", [Message("user", ["x"])])) == ""  # a null content reads as empty


def _stool_folder(tmp_path: Path) -> Path:
    d = tmp_path / "stool"
    (d / "manual").mkdir(parents=True)
    (d / "parts").mkdir()
    img = png_bytes(np.full((8, 8, 3), 100, np.uint8))
    for name in ("cover.png", "step_1.png", "step_2.png"):
        (d / "manual" / name).write_bytes(img)
    (d / "item.json").write_text(json.dumps({
        "name": "stool", "family": "stool", "parts_ct": 4, "assembly_tree": [[0, 1, 2], 3],
        "geometric_equivalence_relation": {"0": ["0", "1", "2"], "1": ["0", "1", "2"], "2": ["0", "1", "2"],
                                           "3": ["3"]},
        "part_names": {"0": "leg", "1": "leg", "2": "leg", "3": "seat"},
        "steps": [{"step_id": 0, "parts": ["0", "1", "2"]}, {"step_id": 1, "parts": ["0,1,2", "3"]}]}))
    return d


def test_item_folder_with_a_rendered_manual(tmp_path, server, key) -> None:
    from m2s_ros.core.graph.planner import folder_inputs

    d = _stool_folder(tmp_path)
    rec = load_item(d)
    assert rec.part_names[3] == "seat" and rec.equivalence == [[0, 1, 2], [3]]
    inp = folder_inputs(rec, d, with_images=True)
    assert inp.cover_page and len(inp.step_images) == 2 and len(inp.manual_pages) == 3
    inp.scene_image = inp.cover_page
    server.script = [("ok", '[{"name": "leg", "label": 0}, {"name": "leg", "label": 1}, {"name": "leg", "label": 2},'
                            ' {"name": "seat", "label": 3}]'), ("ok", "[]"), ("ok", "plan"), ("ok", "[[0, 1, 2], 3]")]
    res = ManualPlanner(backend(server, key)).plan(inp)
    assert res.provenance["equivalence_source"] == "item.json geometric_equivalence_relation"
    assert res.to_json("stool")["equivalence"] == [[0, 1, 2]]
    # annotated: the item's own steps
    b = make_backend("annotated")
    b.register(rec)
    j = ManualPlanner(b).plan(folder_inputs(rec, d, with_images=False)).to_json("stool")
    assert j["tree"] == [[0, 1, 2], 3] and [p["name"] for p in j["parts"]] == ["leg", "leg", "leg", "seat"]
