"""A node's standby process (a "zygote"): it loads what the node's module and its start-up import, waits off the
ROS graph, and when told to go runs the module as `python -m MODULE ARGS...` would.

    python -m m2s_ros.ros.standby [--log PATH] [--warm MODULE]... MODULE [ARGS...]

The orchestrator's side is `Orchestrator._start_standby` / `_spawn`. stdin and stdout are pipes to it: once warm the
standby writes `warm <seconds> <rss_kb>` on stdout; the line `go` on stdin makes it the node: its stdout and stderr
become the node's log (appended to, as a fresh node's are), stdin /dev/null, and MODULE runs as __main__ with the
sys.argv `python -m` gives it, so the node's main() parses the same arguments and its parameters, environment and
run-time-state restore (M2S_CELL_RUN_DIR) are those of a fresh process. Any other line, or EOF (the orchestrator
gone, or the standby dropped), ends it with exit code 0. Until it goes, its own output goes to stderr (the
orchestrator's `<node>.standby.log`).

It never calls rclpy.init: importing rclpy loads Fast DDS (which starts two idle threads) but creates no participant
and opens no socket, so a standby is not on the ROS graph and does not take the node's name. Nothing is forked: a
standby is a fresh interpreter that paused between its imports and main(). What a module computes at import dates
from when the standby warmed, not from when it goes live (an environment variable or a file read at import; the
standby has the node's environment, and its spec is checked against the node's when it goes live).
"""
from __future__ import annotations

import importlib
import inspect
import os
import re
import runpy
import sys
import time

_MSG_MODULE = re.compile(r"^\w+\.(msg|srv|action)\._\w+$")


def rss_kb() -> int:
    """This process's resident set size (kB), from /proc (0 where there is none)."""
    try:
        with open("/proc/self/status") as f:
            return next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), 0)
    except OSError:
        return 0


def warm_type_support() -> int:
    """Load the C type support of every ROS message and service type imported so far, as a node's first publisher,
    subscription or service would (rosidl_generator_py with its IDL parser, and one extension per package): pure
    library loading, no DDS. Returns how many types were loaded."""
    loaded = 0
    for name in [n for n in sys.modules if _MSG_MODULE.match(n)]:
        for obj in list(vars(sys.modules[name]).values()):
            if isinstance(obj, type) and type(obj).__name__.startswith("Metaclass_") \
                    and getattr(obj, "_TYPE_SUPPORT", 0) is None:
                try:
                    type(obj).__import_type_support__()
                    loaded += 1
                except Exception:  # noqa: BLE001 - the node loads it itself, and reports a failure, when it starts
                    pass
    return loaded


def warm(module: str, extra: tuple[str, ...] | list[str] = ()) -> None:
    """Load what the node's start-up would: the module's imports (its own code runs under another name: in
    sys.modules under its own, runpy would warn when it runs it as __main__), `extra` modules, message type support,
    and inspect's module-by-file cache (rclpy's logger finds its caller's module with inspect on every call; the
    first call realpaths every loaded module's file, some 13,000 lstat calls: 0.15-0.5 s of a node's start)."""
    runpy.run_module(module, run_name="__m2s_standby__")
    for name in extra:
        importlib.import_module(name)
    warm_type_support()
    inspect.getframeinfo(sys._getframe())


def _parse(argv: list[str]) -> tuple[str | None, list[str], str, list[str]]:
    log, extra = None, []
    i = 0
    while i < len(argv) and argv[i].startswith("--"):
        opt, _, val = argv[i].partition("=")
        if not val:
            i += 1
            val = argv[i]
        if opt == "--log":
            log = val
        elif opt == "--warm":
            extra.append(val)
        else:
            raise SystemExit(f"m2s_ros.ros.standby: unknown option {opt}")
        i += 1
    if i >= len(argv):
        raise SystemExit("usage: python -m m2s_ros.ros.standby [--log PATH] [--warm MODULE]... MODULE [ARGS...]")
    return log, extra, argv[i], argv[i + 1:]


def main(argv: list[str] | None = None) -> int:
    log, extra, module, args = _parse(sys.argv[1:] if argv is None else argv)
    t0 = time.monotonic()
    status = os.dup(1)  # the status pipe; fd 1 goes to stderr so that a print while warming cannot fill the pipe
    os.dup2(2, 1)
    warm(module, extra)
    os.write(status, f"warm {time.monotonic() - t0:.2f} {rss_kb()}\n".encode())
    os.close(status)
    if sys.stdin.readline().strip() != "go":
        return 0
    sys.stdout.flush()
    sys.stderr.flush()
    if log:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    sys.argv = [module, *args]  # run_module puts the module's file in argv[0], as `python -m` does
    runpy.run_module(module, run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
