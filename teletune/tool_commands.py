"""``teletune batch``, ``omni-check`` and ``precompile``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    pass  # imported where used: a name error answers before numpy loads

from .cli_common import builtin_ids


def cmd_batch(args: argparse.Namespace) -> int:
    """Expand the batch (refused up front, naming the run, path and value, if any run is bad),
    run it with a progress bar, write results.{json,csv,parquet} and figures/METRIC.png."""
    from tqdm import tqdm

    from scenarios import ScenarioError
    from scenarios.batch import load_batch
    from server.batches import figures, probe_realtime, run_batch, write_results

    if args.workers is not None and args.workers < 1:
        print(f"teletune batch: --workers {args.workers}: allowed: 1 or more", file=sys.stderr)
        return 2
    if args.backend == "dask" and not args.address:
        print("teletune batch: --backend dask needs --address, the scheduler's (e.g. tcp://127.0.0.1:8786)",
              file=sys.stderr)
        return 2
    try:
        spec = load_batch(args.file)
        total = len(spec.runs())
        if spec.mode == "realtime":
            if args.backend == "dask":
                raise ScenarioError("mode = 'realtime': a realtime batch runs one run at a time through this "
                                    "machine's worker; drop --backend dask")
            probe_realtime(spec)
    except ScenarioError as exc:
        print(f"teletune batch: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or f"out/{spec.name}")
    with tqdm(total=total, desc=f"batch {spec.name}", unit="run", file=sys.stderr, disable=args.json) as bar:
        def progress(done: int, n: int) -> None:
            bar.update(done - bar.n)

        try:
            rows = run_batch(spec, args.workers, progress, backend=args.backend, address=args.address)
        except OSError as exc:  # the Dask scheduler cannot be reached
            print(f"teletune batch: --address {args.address}: {exc}", file=sys.stderr)
            return 2
    files = write_results(rows, out) + figures(spec, rows, out / "figures")
    failed = sum(r["status"] == "failed" for r in rows)
    stopped = sum(r["status"] == "stopped" for r in rows)
    summary = {"name": spec.name, "runs": len(rows), "failed": failed, "stopped": stopped, "backend": args.backend,
               "files": [str(f) for f in files]}
    print(json.dumps(summary) if args.json else
          f"{len(rows)} runs, {failed} failed, {stopped} cut by a stop rule; results in {out}/")
    return 0


def cmd_omni_check(args: argparse.Namespace) -> int:
    """``teletune omni check``: exit 0 when everything is as expected, 1 with findings to look
    at, 2 when the library or the device cannot be opened."""
    from server.realtime import hd

    from .omni_check import check, report

    def ask(question: str) -> bool:
        if not sys.stdin.isatty():
            print("no terminal to confirm the torque test: skipped (--yes applies it)", file=sys.stderr)
            return False
        return input(question).strip().lower() in ("y", "yes")

    try:
        found = check(args.libhd, args.device, seconds=args.seconds, torque_mNm=args.torque,
                      yes=args.yes and not args.no_torque, confirm=None if args.no_torque else ask,
                      say=(lambda m: print(m, file=sys.stderr)), calibration_timeout=args.wait)
    except (hd.HDUnavailable, hd.HDError, hd.HDServoUnavailable) as exc:
        print(f"teletune omni check: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"teletune omni check: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(found) if args.json else report(found))
    return 0 if found["ok"] else 1


def cmd_precompile(args: argparse.Namespace) -> int:
    """Every kernel a built-in scenario uses, compiled into the cache (robots._cache), in
    ``--jobs`` processes (teletune/precompile.py says how the work is split)."""
    from tqdm import tqdm

    from .precompile import parse_job, precompile

    if args.jobs is not None and args.jobs < 1:
        print(f"teletune precompile: --jobs {args.jobs}: allowed: 1 or more", file=sys.stderr)
        return 2
    try:
        only = None if args.only is None else [parse_job(j, builtin_ids() or []) for j in args.only]
    except ValueError as exc:
        print(f"teletune precompile: {exc}", file=sys.stderr)
        return 2
    bar = None
    t_start = time.monotonic()
    last: dict[str, Any] = {"done": 0, "total": None, "last": None}

    def write_progress(state: dict[str, Any]) -> None:
        """The progress file of --progress-file (`teletune serve --precompile` reads it for
        /api/health): written whole and renamed into place, so a reader never sees half of it."""
        if args.progress_file is None:
            return
        path = Path(args.progress_file)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({**state, "elapsed_s": round(time.monotonic() - t_start, 1)}))
        tmp.replace(path)

    def progress(done: int, total: int, what: str) -> None:
        nonlocal bar
        last.update(done=done, total=total, last=what)
        write_progress({**last, "finished": False, "error": None})
        if bar is None:  # no time-left estimate: the units differ too much in size for one
            bar = tqdm(total=total, desc="compiling kernels", unit="unit", file=sys.stderr, disable=args.json,
                       bar_format="{desc}: {n_fmt}/{total_fmt} |{bar}| {elapsed} {postfix}")
        if done:
            bar.update(1)
            bar.set_postfix_str(f"done: {what}")

    try:
        out = precompile(args.jobs, progress, only=only)
    except BaseException as exc:
        write_progress({**last, "finished": True, "error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        if bar is not None:
            bar.close()
    write_progress({**last, "finished": True, "error": None, "seconds": out["seconds"]})
    servo = out["omni_servo"]
    print(json.dumps(out) if args.json else f"compiled kernels cached in {out['cache']} ({out['seconds']} s, "
          f"{out['jobs']} processes); the Omni's servo callback: {servo}")
    return 0


__all__ = ["cmd_batch", "cmd_omni_check", "cmd_precompile"]
