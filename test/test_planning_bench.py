"""`m2s-bench motion` from the command line: table, then one JSON object as the last line."""
import json

from m2s_ros.evaluation.motion_bench import main


def test_motion_bench_cli(capsys):
    assert main(["--queries", "2", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("checker")
    res = json.loads(out[-1])
    for k in ("success", "plan_ms", "checks_per_s", "duration_ratio", "pybullet"):
        assert k in res
    assert set(res["plan_ms"]) == {"median", "p95"}
    assert res["queries"] == 2 and 0.0 <= res["success"] <= 1.0
    assert res["pybullet"]["queries"] == 2 and "checks_per_s" in res["pybullet"]
