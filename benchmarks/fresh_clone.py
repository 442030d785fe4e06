"""The first run as a new user meets it: a fresh clone with empty caches, then ``make run``.

Clones this checkout's HEAD into a temporary directory, with its own pip cache, kernel cache,
byte code and data directory, and measures on this machine:

* ``make run`` (venv, pip install from the registry, ``teletune serve --precompile``): the time
  until ``/api/health`` answers, and until the default study (ch8) runs over REST (created,
  started, 100 recorded rows), its kernels compiling on demand;
* the background compilation of every built-in scenario (``/api/health``'s ``kernels``);
* then, warm, each against a bare ``python -c 'import numpy, pydantic'`` timed in the same run
  (the baseline): ``teletune run ch3-emk --duration 1``, an unknown scenario, a bad value, and
  ``teletune serve`` to ``/api/health``.

Prints a table (seconds and ratios to the baseline) and, with ``--json``, one JSON object.
Takes 10-15 minutes on the project's 2-core machine; run it on a quiet one::

    .venv/bin/python benchmarks/fresh_clone.py [--json] [--keep]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get(url: str, timeout: float = 2.0) -> dict | None:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return json.loads(r.read())
    except OSError:
        return None


def post(url: str, body: dict | None = None) -> dict:
    data = json.dumps(body or {}).encode()
    req = urllib.request.Request(url, data=data, headers={"content-type": "application/json"}, method="POST")
    with urllib.request.urlopen(req, timeout=600) as r:
        return json.loads(r.read())


def timed(cmd: list[str], env: dict, cwd: Path, runs: int = 3, after=None) -> tuple[float, int]:
    """The median wall time [s] of ``runs`` runs of ``cmd``, and its last exit code; ``after``,
    untimed, after each run (waiting for a run's background figures: they must not take the
    next run's CPU)."""
    times, code = [], 0
    for _ in range(runs):
        t = time.perf_counter()
        code = subprocess.run(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
        times.append(time.perf_counter() - t)
        if after is not None:
            after()
    return statistics.median(times), code


def until(cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise SystemExit(f"fresh_clone: {what} did not happen within {timeout:.0f} s")
        time.sleep(0.2)


def serve_to_health(py: Path, env: dict, cwd: Path, data: Path, runs: int = 3) -> float:
    times = []
    for _ in range(runs):
        port = free_port()
        t = time.perf_counter()
        p = subprocess.Popen([str(py), "-m", "teletune.cli", "serve", "--no-dashboard", "--no-warm", "--port", str(port),
                              "--data-dir", str(data)], env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        until(lambda: get(f"http://127.0.0.1:{port}/api/health", 0.5), 60, "serve's /api/health")
        times.append(time.perf_counter() - t)
        p.send_signal(signal.SIGINT)
        p.wait(30)
    return statistics.median(times)


WARM_ROWS = [("warm teletune run ch3-emk --duration 1", ["run", "ch3-emk", "--duration", "1"], 4.0),
             ("the same, --figures wait (figures drawn before it returns)",
              ["run", "ch3-emk", "--figures", "wait", "--duration", "1"], None),
             ("teletune run no-such-scenario", ["run", "no-such-scenario"], 1.5),
             ("teletune run ch3-emk --duration nan", ["run", "ch3-emk", "--duration", "nan"], 1.5),
             ("teletune run ch3-emk --set gains.Kr=abc", ["run", "ch3-emk", "--set", "gains.Kr=abc"], 1.5),
             ("teletune run ch3-emk --set gains.Kr=-1", ["run", "ch3-emk", "--set", "gains.Kr=-1"], 1.5)]


#: the floors under the targets (issue 24's note): a program that validates one value with one
#: pydantic model, and one with numba ready to load a kernel (its import, its target registry, and
#: the scipy.linalg that the registry's BLAS check imports), before any kernel is loaded
FLOORS = [("floor: one pydantic model validating one value",
           "import numpy, pydantic\nclass M(pydantic.BaseModel):\n    x: float = pydantic.Field(1.0, ge=0)\nM(x=2)"),
          ("floor: numba ready to load a kernel (its import, target registry and BLAS check)",
           "import numpy, pydantic, numba\nfrom numba.core.registry import cpu_target\ncpu_target.target_context.refresh()")]


def warm_rows(py: Path, env: dict, cwd: Path, out_dir: Path) -> tuple[float, list[dict]]:
    """The baseline import and each warm command's median time and ratio to it, the floors first."""
    base, _ = timed([str(py), "-c", "import numpy, pydantic"], env, cwd, runs=5)
    rows = []
    for name, code in FLOORS:
        s, rc = timed([str(py), "-c", code], env, cwd, runs=5)
        rows.append({"what": name, "s": round(s, 3), "ratio": round(s / base, 2), "target_ratio": None, "exit": rc})
    done = out_dir / "figures.json"

    def figures_done() -> None:  # the background drawer of a run: finished before the next run
        if argv[-1] == "1":
            until(done.exists, 120.0, "the background figures")

    for name, argv, target in WARM_ROWS:
        extra = ["--out", str(out_dir)] if argv[-1] == "1" else []
        s, code = timed([str(py), "-m", "teletune.cli", *argv, *extra], env, cwd, after=figures_done)
        rows.append({"what": name, "s": round(s, 3), "ratio": round(s / base, 2), "target_ratio": target, "exit": code})
    return base, rows


def warm_only(args: argparse.Namespace) -> int:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="")
    tmp = Path(tempfile.mkdtemp(prefix="teletune-warm-"))
    try:
        base, rows = warm_rows(Path(sys.executable), env, ROOT, tmp / "out")
        health = serve_to_health(Path(sys.executable), env, ROOT, tmp / "data")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps({"baseline_import_s": round(base, 3), "rows": rows, "serve_to_health_s": round(health, 2)}))
        return 0
    print(f"warm, this checkout ({os.cpu_count()} cores)\n| step | s | target |\n| --- | --- | --- |")
    print(f"| bare import numpy, pydantic (baseline) | {base:.3f} | |")
    for r in rows:
        target = "" if r["target_ratio"] is None else f"<= {r['target_ratio']}x"
        print(f"| {r['what']} | {r['s']} ({r['ratio']}x) | {target} |")
    print(f"| teletune serve -> /api/health | {health:.2f} | <= 1.5 |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", action="store_true", help="keep the temporary clone")
    ap.add_argument("--warm-only", action="store_true",
                    help="only the warm measurements, on this checkout and its caches (no clone, no install)")
    args = ap.parse_args()
    if args.warm_only:
        return warm_only(args)
    tmp = Path(tempfile.mkdtemp(prefix="teletune-fresh-"))
    clone = tmp / "teletune"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("TELETUNE_", "NUMBA_", "VIRTUAL_ENV"))}
    env.update(PIP_CACHE_DIR=str(tmp / "pip"), XDG_CACHE_HOME=str(tmp / "xdg"), TELETUNE_CACHE_DIR=str(tmp / "kernels"),
               PYTHONDONTWRITEBYTECODE="")
    out: dict = {"commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                          text=True).stdout.strip()}
    serve = None
    try:
        subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], check=True)
        port, vport, data = free_port(), free_port(), tmp / "data"
        t0 = time.perf_counter()
        serve = subprocess.Popen(["make", "run", f"SERVE_ARGS=--port {port} --viser-port {vport} --data-dir {data}"],
                                 cwd=clone, env=env, stdout=open(tmp / "make-run.log", "w"), stderr=subprocess.STDOUT,
                                 start_new_session=True)
        api = f"http://127.0.0.1:{port}/api"
        until(lambda: get(f"{api}/health"), 900, "make run's /api/health")
        out["make_run_to_health_s"] = round(time.perf_counter() - t0, 1)
        eid = post(f"{api}/experiments", {"scenario": "ch8-teleop-redundant", "mode": "realtime", "duration_s": 600})["id"]
        post(f"{api}/experiments/{eid}/start")
        until(lambda: (get(f"{api}/experiments/{eid}") or {}).get("loop", {}).get("ticks", 0) >= 100, 900,
              "ch8 running")
        out["make_run_to_ch8_running_s"] = round(time.perf_counter() - t0, 1)
        post(f"{api}/experiments/{eid}/stop")
        k = until(lambda: (lambda h: h["kernels"] if h and h["kernels"] and h["kernels"]["finished"] else None)(
            get(f"{api}/health")), 3600, "the background precompile")
        out["background_precompile_s"] = k.get("seconds")
        out["background_precompile_error"] = k.get("error")
        out["make_run_to_all_compiled_s"] = round(time.perf_counter() - t0, 1)
        os.killpg(serve.pid, signal.SIGINT)
        serve.wait(60)
        serve = None
        py = clone / ".venv" / "bin" / "python"
        base, out["rows"] = warm_rows(py, env, clone, tmp / "out")
        out["baseline_import_s"] = round(base, 3)
        out["serve_to_health_s"] = round(serve_to_health(py, env, clone, tmp / "data2"), 2)
    finally:
        if serve is not None and serve.poll() is None:
            os.killpg(serve.pid, signal.SIGKILL)
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"fresh clone of {out['commit']}, this machine ({os.cpu_count()} cores)")
    print("| step | s | target |\n| --- | --- | --- |")
    print(f"| make run -> /api/health | {out['make_run_to_health_s']} | |")
    print(f"| make run -> ch8 running over REST | {out['make_run_to_ch8_running_s']} | <= 120 |")
    print(f"| make run -> every kernel compiled (background) | {out['make_run_to_all_compiled_s']} | out of the way |")
    print(f"| bare import numpy, pydantic (baseline) | {out['baseline_import_s']} | |")
    for r in out["rows"]:
        target = "" if r["target_ratio"] is None else f"<= {r['target_ratio']}x"
        print(f"| {r['what']} | {r['s']} ({r['ratio']}x) | {target} |")
    print(f"| teletune serve -> /api/health | {out['serve_to_health_s']} | <= 1.5 |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
