"""The ``teletune`` command line.

* ``teletune robots [--json]``: the available robots.
* ``teletune demo [--robot NAME] [--duration S] [--out DIR] [--json]``: a joint PD
  simulation through a sequence of poses, with its time series and figures.
* ``teletune scenarios [--json]``: the built-in thesis scenarios.
* ``teletune run ID|FILE [--set path=value ...] [--duration S] [--mode continuous|sampled]
  [--rate HZ] [--out DIR] [--json]``: one scenario; writes CSV, .mat and PNG figures, and with
  ``--json`` a summary object on the last line of stdout. Teleoperation scenarios (Chapters
  7-8) add xE_final, xE_rms, g_final, f_contact_max, energy_operator, energy_environment.
* ``teletune delay ID [--delays 0,0.005,0.02] [--jitter S] [--loss P]``: a teleoperation
  scenario over delayed channels, with the figure delay.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    pass  # imported where used: a name error answers before numpy loads

from .cli_common import finite, unknown_scenario
from .run_command import cmd_delay, cmd_demo, cmd_run
from .tool_commands import cmd_batch, cmd_omni_check, cmd_precompile


def _cmd_robots(args: argparse.Namespace) -> int:
    from robots import describe_all

    rows = describe_all()
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            dims = f"n={r['n']} m={r['m']}" if "n" in r else ""
            print(f"{r['name']:<18} {dims:<9} {r['description']}")
    return 0


def _cmd_scenarios(args: argparse.Namespace) -> int:
    import scenarios

    rows = []
    for sid in scenarios.available():
        sc = scenarios.load(sid)
        robot = sc.robot if isinstance(sc, scenarios.ArmScenario) else f"{sc.master}->{sc.slave}"
        rows.append({"id": sid, "title": sc.title, "thesis": sc.thesis, "robot": robot, "kind": sc.kind,
                     "duration": sc.duration, "method": sc.method, "dt": sc.dt})
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['id']:<28} {r['robot']:<20} {r['duration']:>6g} s  {r['title']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teletune", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("robots", help="list the available robots")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_robots)
    p = sub.add_parser("demo", help="simulate a PD demo and write its figures")
    p.add_argument("--robot", default="omni")
    p.add_argument("--duration", type=finite, default=8.0)
    p.add_argument("--out", default="out/demo")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("scenarios", help="list the built-in thesis scenarios")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_scenarios)
    p = sub.add_parser("run", help="run one scenario and write its data and figures")
    p.add_argument("scenario", help="a built-in scenario id or a TOML file")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override, e.g. gains.Kr=5 (repeatable)")
    p.add_argument("--duration", type=finite)
    p.add_argument("--mode", choices=["continuous", "sampled"])
    p.add_argument("--rate", type=finite, help="law rate in sampled mode, or the loop rate with --realtime [Hz]")
    p.add_argument("--realtime", action="store_true", help="run in the realtime worker against a device, in real time")
    p.add_argument("--device", default="sim", help="with --realtime: sim (default), omni (the default Omni), "
                   "omni:NAME (one by its OpenHaptics name), omni:MASTER,SLAVE (two Omnis, a teleoperation scenario)")
    p.add_argument("--libhd", help="with --device omni: path of libHD.so (default $TELETUNE_LIBHD, then the system's)")
    p.add_argument("--law-wrapper", metavar="MODULE:FUNCTION", help="with --realtime: wrap the law (plugins, tests)")
    p.add_argument("--miss-limit", type=int, default=20,
                   help="with --realtime: more missed ticks in a row than this (default 20) are a safe stop "
                   "on the Omni and a reported stall on the simulator")
    p.add_argument("--out", help="output folder (default out/ID)")
    p.add_argument("--figures", choices=("wait", "background", "none"),
                   help="draw the PNG figures before returning (wait, the default with --json), in a background "
                   "process that writes OUT/figures.json when done (background, the default otherwise), or not "
                   "at all (none); offline runs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("delay", help="run a teleoperation scenario over delayed channels; figure delay.png")
    p.add_argument("scenario")
    p.add_argument("--delays", default="0,0.005,0.02,0.05", help="one-way delays [s], comma-separated")
    p.add_argument("--jitter", type=finite, default=0.0, help="jitter [s] on top of each delay")
    p.add_argument("--loss", type=finite, default=0.0, help="packet-loss probability")
    p.add_argument("--set", action="append", metavar="PATH=VALUE")
    p.add_argument("--duration", type=finite)
    p.add_argument("--out", help="output folder (default out/ID-delay)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_delay)
    p = sub.add_parser("batch", help="run a batch of offline experiments (a sweep over a scenario) on local processes "
                       "or a Dask cluster")
    p.add_argument("file", help="the batch spec, TOML or JSON (scenarios.batch.BatchSpec)")
    p.add_argument("--backend", choices=("local", "dask"), default="local",
                   help="local: a process pool here (default); dask: the Dask distributed scheduler at --address")
    p.add_argument("--address", help="the Dask scheduler, e.g. tcp://127.0.0.1:8786 (with --backend dask)")
    p.add_argument("--workers", type=int, help="worker processes of the local backend (default: the CPU count)")
    p.add_argument("--out", help="output folder (default out/NAME)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_batch)
    p = sub.add_parser("omni", help="the PHANToM Omni on this machine")
    osub = p.add_subparsers(dest="omni_cmd", required=True)
    p = osub.add_parser("check", help="self-test with the device attached: calibration, the joint angles against "
                        "the model's kinematics (2.46), the torque signs")
    p.add_argument("--device", help="the device's name as OpenHaptics knows it (default: the default device)")
    p.add_argument("--libhd", help="path of libHD.so (default $TELETUNE_LIBHD, then the system's)")
    p.add_argument("--seconds", type=finite, default=5.0, help="how long to read while you move the stylus (default 5)")
    p.add_argument("--torque", type=finite, default=25.0, help="the test torque per joint [mN m] (default 25, at most 100)")
    p.add_argument("--yes", action="store_true", help="apply the test torques without asking (scripts)")
    p.add_argument("--no-torque", action="store_true", help="skip the torque test")
    p.add_argument("--wait", type=finite, default=10.0, help="how long to wait for the calibration [s] (default 10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_omni_check)
    p = sub.add_parser("precompile", help="compile and cache every kernel (make install runs it; later runs start at once)")
    p.add_argument("--jobs", type=int, help="processes that compile at once (default: 2, or 1 on a single core)")
    p.add_argument("--progress-file", help="keep this JSON file up to date: done, total, the last unit, finished, "
                   "error (teletune serve --precompile shows it in /api/health)")
    p.add_argument("--only", action="append", metavar="KIND:ID",
                   help="compile only this job, loop:ID (a scenario's realtime loop) or offline:ID (repeatable; in "
                   "this process, in order; `make run` compiles the default study so while the rest installs)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_precompile)
    p = sub.add_parser("serve", help="the REST API, the store and the realtime worker, on the simulator by default")
    p.add_argument("--host", default="127.0.0.1", help="the address to bind (default 127.0.0.1; off loopback a token "
                   "is required)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--viser-port", type=int, default=8080, help="the 3D dashboard's port (always bound to 127.0.0.1)")
    p.add_argument("--no-dashboard", action="store_true", help="serve the REST API only, no 3D dashboard")
    p.add_argument("--dashboard-fps", type=finite, default=60.0,
                   help="frames a second the 3D view is sent at, 1-240 (default 60; lower it on a slow host: each "
                   "frame is rendered by every open page)")
    p.add_argument("--data-dir", help="recordings and the SQLite store (default: the per-user data directory)")
    p.add_argument("--db", help="the store's URL, e.g. postgresql://user@host/db (default: SQLite in the data directory)")
    p.add_argument("--token", help="the bearer token clients must send (default $TELETUNE_TOKEN; generated off loopback)")
    p.add_argument("--cors", action="append", metavar="ORIGIN", help="allow this browser origin (repeatable)")
    p.add_argument("--no-warm", action="store_true", help="do not keep a worker process ready")
    p.add_argument("--precompile", action="store_true",
                   help="compile every built-in scenario's kernels in the background (teletune precompile, at a "
                   "lower priority; progress in /api/health's 'kernels'), so that studies start at once later; "
                   "`make run` uses it")
    p.add_argument("--law-wrapper", metavar="MODULE:FUNCTION",
                   help="wrap the law of every realtime experiment (plugins, tests; the server decides it, no client)")
    p.set_defaults(func=_cmd_serve)
    args = parser.parse_args(argv)
    if args.cmd in ("run", "delay"):
        code = unknown_scenario(args.cmd, args.scenario)
        if code is not None:
            return code
    return int(args.func(args))


def _cmd_serve(args: argparse.Namespace) -> int:
    from server.serve import serve

    if not 0 < args.port < 65536:
        print(f"teletune serve: --port {args.port}: allowed: 1-65535", file=sys.stderr)
        return 2
    if not args.no_dashboard and not 0 < args.viser_port < 65536:
        print(f"teletune serve: --viser-port {args.viser_port}: allowed: 1-65535", file=sys.stderr)
        return 2
    if not 1.0 <= args.dashboard_fps <= 240.0:
        print(f"teletune serve: --dashboard-fps {args.dashboard_fps:g}: allowed: 1-240", file=sys.stderr)
        return 2
    try:
        return serve(args.host, args.port, args.data_dir, args.db, args.token, warm=not args.no_warm, cors=args.cors,
                     viser_port=None if args.no_dashboard else args.viser_port, law_wrapper=args.law_wrapper,
                     dashboard_fps=args.dashboard_fps, precompile=args.precompile)
    except ValueError as exc:
        print(f"teletune serve: {exc}", file=sys.stderr)
        return 2


def entry() -> None:
    """The ``teletune`` command: :func:`main`, then the exit handlers, then the exit itself
    without the interpreter's teardown of every module and object (0.3-0.4 s after the kernels
    are loaded: freeing numba's and LLVM's objects one by one, for nothing). Every file the
    commands write is closed when they return; stdout and stderr are flushed here."""
    import atexit
    import logging

    try:
        code = main()
    except SystemExit as exc:  # argparse's errors and --help
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if exc.code is not None and not isinstance(exc.code, int):
            print(exc.code, file=sys.stderr)
    atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can reach it
            code = code or 1
    os._exit(code)


if __name__ == "__main__":
    entry()
