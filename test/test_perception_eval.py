"""`m2s-eval perception` from the command line: one trial, the JSON summary on the last line."""
from __future__ import annotations

import json

from m2s_ros.evaluation import perception_eval


def test_eval_cli_prints_the_summary_json_last(capsys) -> None:
    assert perception_eval.main(["--trials", "1", "--json"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    s = json.loads(last)
    assert set(s) == {"identified", "trans_mm", "rot_deg", "seconds"}
    assert set(s["trans_mm"]) == {"median", "p95"} and set(s["rot_deg"]) == {"median", "p95"}
    assert s["identified"] >= 0.8 and s["trans_mm"]["median"] < 5.0 and s["rot_deg"]["median"] < 3.0
