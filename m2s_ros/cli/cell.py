"""`m2s-cell`: bring the cell up (`up`), stop it (`down`), run the main job (`demo`)."""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from m2s_ros.ros.graph_cache import cell_pid_file, graph_cache_file
from m2s_ros.ros.orchestrator import DEFAULT_NODES, NodeStartError, Orchestrator

log = logging.getLogger("m2s_ros.cell")




def _domain(arg: int | None) -> int:
    return arg if arg is not None else int(os.environ.get("ROS_DOMAIN_ID", "0"))


def cmd_up(a: argparse.Namespace) -> int:
    nodes = [n.strip() for n in a.nodes.split(",") if n.strip()] if a.nodes else DEFAULT_NODES
    domain = _domain(a.domain_id)
    orch = Orchestrator(nodes=nodes, config=a.config, domain_id=domain, max_restarts=a.max_restarts,
                        run_dir=Path(a.run_dir) if a.run_dir else None, graph_cache=graph_cache_file(domain),
                        standby=not a.no_standby)
    print(f"m2s-cell: domain {domain}, config {orch.config}, logs in {orch.run_dir}", flush=True)

    def on_signal(signum: int, _frame: object) -> None:
        orch._stopping.set()  # run() returns; stop() below does the ordered shutdown

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        orch.start(timeout=a.start_timeout)
    except NodeStartError as e:
        print(f"m2s-cell: {e}", file=sys.stderr)
        return 1
    for n in orch.nodes:
        print(f"  {n.name:<20} pid {n.pid}", flush=True)
    pid_file = cell_pid_file(domain)
    pid_file.parent.mkdir(parents=True, exist_ok=True)
    pid_file.write_text(str(os.getpid()))
    if not orch.settle_graph_cache():
        print("m2s-cell: the graph cache does not hold the whole cell yet; `m2s ... list` discovers for itself",
              flush=True)
    print("m2s-cell: all nodes up; Ctrl-C to stop", flush=True)
    try:
        orch.run()
    finally:
        t0 = time.monotonic()
        orch._stopping.clear()
        orch.stop()
        pid_file.unlink(missing_ok=True)
        print(f"m2s-cell: stopped in {time.monotonic() - t0:.1f} s", flush=True)
    return 0


def cmd_down(a: argparse.Namespace) -> int:
    pid_file = cell_pid_file(_domain(a.domain_id))
    if not pid_file.exists():
        print(f"m2s-cell: no running cell in domain {_domain(a.domain_id)}", file=sys.stderr)
        return 1
    pid = int(pid_file.read_text())
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pid_file.unlink(missing_ok=True)
        print("m2s-cell: the cell was not running (stale pid file removed)")
        return 0
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            gone = True
        else:
            gone = not pid_file.exists()  # `up` removes it last; its zombie may linger until its parent reaps it
        if gone:
            print("m2s-cell: stopped")
            return 0
        time.sleep(0.1)
    print("m2s-cell: the cell did not stop within 20 s", file=sys.stderr)
    return 1


def cmd_demo(a: argparse.Namespace) -> int:
    from m2s_ros.cli.demo import run_demo

    def on_sigterm(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # as Ctrl-C: the cell's context stops every node (SIGTERM alone left them running)

    signal.signal(signal.SIGTERM, on_sigterm)

    result = run_demo(config=a.config, domain_id=_domain(a.domain_id) if a.domain_id is not None else None,
                      job=a.job, quiet=a.json)
    if a.json:
        print(json.dumps({k: result.get(k) for k in ("steps_done", "steps_total", "seconds", "report")}
                         | {k: v for k, v in result.items() if k not in ("steps_done", "steps_total", "seconds", "report")}))
    # a run that produced its report ran: failed steps are results (with reasons), not a crash of the command
    return 0 if result.get("report") else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="m2s-cell", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    up = sub.add_parser("up", help="start every node, supervise, stop all on Ctrl-C")
    up.add_argument("--config", default=None, help="ROS 2 params YAML (default config/cell.yaml)")
    up.add_argument("--domain-id", type=int, default=None)
    up.add_argument("--nodes", default=None, help=f"comma-separated subset of: {','.join(DEFAULT_NODES)}")
    up.add_argument("--max-restarts", type=int, default=3)
    up.add_argument("--start-timeout", type=float, default=120.0)
    up.add_argument("--run-dir", default=None)
    up.add_argument("--no-standby", action="store_true",
                    help="no standby processes: a restart starts a new interpreter (saves ~0.7 GB for the cell)")
    up.set_defaults(fn=cmd_up)
    down = sub.add_parser("down", help="stop the cell started by `up` in this domain")
    down.add_argument("--domain-id", type=int, default=None)
    down.set_defaults(fn=cmd_down)
    demo = sub.add_parser("demo", help="the main job: assemble the demo item in the simulated cell")
    demo.add_argument("--config", default=None)
    demo.add_argument("--domain-id", type=int, default=None)
    demo.add_argument("--job", default=None, help="job YAML (default config/jobs/stool.yaml)")
    demo.add_argument("--json", action="store_true")
    demo.set_defaults(fn=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    a = build_parser().parse_args(argv)
    if a.cmd == "up":
        logging.getLogger("m2s_ros.orchestrator").setLevel(logging.INFO)
    try:
        return int(a.fn(a) or 0)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM during a demo: the nodes were stopped on the way out
        print("m2s-cell: interrupted; the cell is stopped", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
