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
import contextlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np  # imported where used: a name error answers before numpy loads


#: the errors that mean bad input (exit code 2, the message on stderr): every one of the
#: project's input errors (GainError, ScenarioError, RobotError, SubtaskError, pydantic's
#: ValidationError) is a ValueError, an unknown name a KeyError. Named by their bases so that
#: an error answers without importing the packages that define them (the robots' kernels).
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, KeyError)


def _cmd_robots(args: argparse.Namespace) -> int:
    from robots import available_robots, get_robot

    rows: list[dict] = []
    for name in available_robots():
        if name == "urdf:PATH":
            rows.append({"name": name, "description": "any URDF file through pinocchio"})
            continue
        rows.append(get_robot(name).describe())
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            dims = f"n={r['n']} m={r['m']}" if "n" in r else ""
            print(f"{r['name']:<18} {dims:<9} {r['description']}")
    return 0


def _progress_bar(desc: str, disable: bool):
    """A tqdm bar on stderr (percent of simulated time) and the callback that advances it."""
    from tqdm import tqdm

    bar = tqdm(total=100, desc=desc, unit="%", file=sys.stderr, disable=disable)
    done = [0]

    def progress(frac: float) -> None:
        k = int(frac * 100)
        bar.update(k - done[0])
        done[0] = k

    return bar, progress


def _cmd_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from controllers import JointPD
    from robots import RobotError, get_robot
    from sim import SimOptions, SimulationError, simulate
    from teletune.figures import joint_figures

    try:
        robot = get_robot(args.robot)
    except (RobotError, KeyError) as exc:
        print(f"teletune demo: {exc}", file=sys.stderr)
        return 2
    lo, hi = robot.limits.q_min, robot.limits.q_max
    poses = [robot.home, lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo), robot.home]
    seg = args.duration / len(poses)

    def reference(t: float) -> np.ndarray:
        ref = np.zeros((2, robot.n))
        ref[0] = poses[min(int(t / seg), len(poses) - 1)]
        return ref

    mass_scale = float(np.linalg.eigvalsh(robot.mass(robot.home)).max())
    w = 2 * np.pi * 2.0  # ~2 Hz closed-loop bandwidth, damping ratio ~0.9
    law = JointPD(robot, {"Kp": min(mass_scale * w * w, 1000.0), "Kd": min(1.8 * mass_scale * w, 100.0)})
    bar, progress = _progress_bar(f"simulating {robot.name}", disable=args.json)

    t0 = time.perf_counter()
    try:
        res = simulate(robot, law, robot.home, duration=args.duration, dt=1e-3, reference=reference,
                       options=SimOptions(saturate=True), progress=progress)
    except (SimulationError, ValueError) as exc:
        print(f"teletune demo: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files = [res.to_csv(out / "timeseries.csv"), res.to_mat(out / "timeseries.mat")]
    files += joint_figures(res, out, f"{robot.name} PD demo")
    summary = {
        "robot": robot.name, "law": law.name, "steps": len(res.t) - 1,
        "e_joint_final": float(np.linalg.norm(res.diag["e_joint"][-1])),
        "tau_max": float(np.abs(res.tau).max()), "sim_time_s": float(res.t[-1]),
        "wall_time_s": time.perf_counter() - t0, "files": [str(f) for f in files],
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {len(files)} files to {out}/ (figures: joints.png, torques.png, task_path.png)")
        print(f"final joint error {summary['e_joint_final']:.3g} rad, wall time {summary['wall_time_s']:.2f} s")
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


def sampled_gain_warning(robot, law, q0: np.ndarray, rate: float, samples: int = 400) -> str | None:
    """Warn when the law's sampled-loop bound (``law.zoh_number``: lambda_max(M^-1 K) T on its
    joint damping gain) exceeds its limit of 2 at q0 or, seeded, anywhere over the joint range
    (the worst case); docs/model-notes.md: K_r = 3 on the RRR arm gives about 3.5 at 1 kHz."""
    import numpy as np

    name = law.zoh_gain() if hasattr(law, "zoh_gain") else None
    if name is None:
        return None
    rng = np.random.default_rng(0)
    qs = [np.asarray(q0, float), *rng.uniform(robot.limits.q_min, robot.limits.q_max, (samples, robot.n))]
    values = [law.zoh_number(q, rate) for q in qs]
    value, at_q0, limit = max(values), values[0], law.zoh_limit
    sym = {"Kr": "K_r", "Kd": "K_d"}.get(name, name)
    if value > limit:
        return (f"warning: lambda_max(M^-1 {sym}) T = {value:.3g} > {limit:g} at {rate:g} Hz (worst case over the "
                f"joint range; {at_q0:.3g} at q0): the sampled loop cannot hold these gains with a "
                f"zero-order hold; expect oscillation or divergence. Lower {sym} by {value / limit:.3g}x or "
                f"raise the rate above {value * rate / limit:.4g} Hz.")
    return None


def _load(args: argparse.Namespace, extra: list[str]) -> Any:
    """The scenario named on the command line with its --set overrides and ``extra`` ones."""
    import scenarios

    sc = scenarios.load(args.scenario)
    sets = list(args.set or []) + extra
    return scenarios.with_overrides(sc, sets) if sets else sc


def _sampled_defaults(sc: Any) -> Any:
    """A sampled single-arm run needs a rate, and a plant step that divides its period: 1 kHz
    when none is given, and the largest step <= the scenario's dt that divides 1/rate (each
    said on stderr)."""
    import numpy as np

    import scenarios

    if sc.kind == "teleop" or sc.mode != "sampled":
        return sc
    if sc.rate is None:
        print("note: sampled mode without a rate: 1000 Hz (--rate HZ to choose)", file=sys.stderr)
        sc = scenarios.with_overrides(sc, {"rate": 1000.0})
    T = 1.0 / sc.rate
    steps = T / sc.dt
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
        dt = T / float(np.ceil(steps - 1e-9))
        print(f"note: dt = {sc.dt:g} s does not divide the sample period 1/rate = {T:g} s; using dt = {dt:.6g} s "
              f"(--set dt=... to choose)", file=sys.stderr)
        sc = scenarios.with_overrides(sc, {"dt": dt})
    return sc


def _cmd_run(args: argparse.Namespace) -> int:
    import scenarios

    if getattr(args, "realtime", False):
        return _run_realtime(args)
    try:
        extra = []
        if args.duration is not None:
            extra.append(f"duration={args.duration!r}")
        if args.mode is not None:
            extra.append(f'mode="{args.mode}"')
        if args.rate is not None:
            extra.append(f"rate={args.rate!r}")
        sc = _load(args, extra)
        sc = _sampled_defaults(sc)
        built = scenarios.build(sc)
    except INPUT_ERRORS as exc:
        print(f"teletune run: {exc}", file=sys.stderr)
        return 2
    if isinstance(built, scenarios.TeleopSetup):
        return _run_teleop(args, sc, built)
    from scenarios.run import arm_summary  # after the input is checked: these load the kernels
    from sim import SimulationError, simulate

    robot, law, kw = built.robot, built.law, built.sim_kwargs()
    if kw["mode"] == "sampled":
        warn = sampled_gain_warning(robot, law, built.q0, float(kw["rate"]))
        if warn:
            print(warn, file=sys.stderr)
    bar, progress = _progress_bar(sc.id, disable=args.json)

    t0 = time.perf_counter()
    failed = None
    res: Any = None
    try:
        res = simulate(built.plant, law, built.q0, built.qd0, progress=progress, **kw)
    except SimulationError as exc:
        failed, res = exc, exc.result
    except ValueError as exc:
        bar.leave = False  # a refused run leaves no bar behind
        bar.close()
        print(f"teletune run: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()  # always: a bar left open leaves its line without a newline
    wall = time.perf_counter() - t0
    out = Path(args.out or f"out/{sc.id}")

    def figures() -> list[Path]:  # matplotlib is loaded only for a run that has figures to draw
        from teletune.figures import task_figures

        return task_figures(res, out, sc.id, law)

    files, drawing = _write_outputs(res, out, figures, _figures_mode(args))
    summary = arm_summary(sc, res, wall, law)
    summary["files"] = [str(f) for f in files]
    summary.update(drawing)
    for eq in ("5.22", "5.23"):
        c = summary.get("gain_conditions", {}).get(eq)
        if c is not None and not c["holds"] and not args.json:
            print(f"note: gain condition ({eq}) does not hold: {c}", file=sys.stderr)
    return _report(args, summary, out, failed,
                   f"{sc.id}: e_final {summary['e_final']:.3g} m, e_max {summary['e_max']:.3g} m, "
                   f"tau_max {summary['tau_max']:.3g} N m, {summary['steps']} steps in {summary['wall_time_s']:.2f} s")


ZOH_WARN = 1.5


def _run_teleop(args: argparse.Namespace, sc: Any, built: Any) -> int:
    from scenarios.run import teleop_summary
    from sim import SimulationError
    from sim.teleop import simulate_teleop

    setup, law = built.teleop, built.law
    zoh0 = law.zoh_number(built.q0, setup.rate)
    if zoh0 > ZOH_WARN:  # on stderr, with or without --json
        print(f"warning: lambda_max(Mbar_E^-1 K_v) T = {zoh0:.3g} > {ZOH_WARN} at {setup.rate:g} Hz at the start: "
              f"the sampled loop is near or beyond what a zero-order hold can hold; expect divergence. "
              f"Lower K_v or raise the rate.", file=sys.stderr)
    bar, progress = _progress_bar(sc.id, disable=args.json)
    t0 = time.perf_counter()
    failed = None
    res: Any = None
    try:
        res = simulate_teleop(setup, built.q0, duration=built.duration, progress=progress)
    except SimulationError as exc:
        failed, res = exc, exc.result
    except ValueError as exc:
        bar.leave = False  # a refused run leaves no bar behind
        bar.close()
        print(f"teletune run: {exc}", file=sys.stderr)
        return 2
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    out = Path(args.out or f"out/{sc.id}")

    def figures() -> list[Path]:
        from teletune.figures import teleop_figures

        return teleop_figures(res, out, sc.id, setup)

    files, drawing = _write_outputs(res, out, figures, _figures_mode(args))
    summary = teleop_summary(sc, res, wall, built)
    summary["files"] = [str(f) for f in files]
    summary.update(drawing)
    g = summary["g_final"]
    return _report(args, summary, out, failed,
                   f"{sc.id}: |x_E| final {summary['xE_final']:.3g} m, rms {summary['xE_rms']:.3g} m, "
                   f"g final {'-' if g is None else f'{g:.3g}'}, contact force max {summary['f_contact_max']:.3g} N, "
                   f"energy in: operator {summary['energy_operator']:.3g} J, environment {summary['energy_environment']:.3g} J; "
                   f"{summary['steps']} samples in {wall:.2f} s")


def _run_realtime(args: argparse.Namespace) -> int:
    """``teletune run ID --realtime``: the scenario in the realtime worker, against a device,
    through a :class:`server.realtime.session.Session`."""

    from server.realtime import messages as msg
    from server.realtime.devices import DeviceUnavailable
    from server.realtime.session import Session
    from server.realtime.spec import ExperimentSpec, WorkerConfig
    from server.realtime.worker import WorkerError

    try:
        sc = _load(args, [])
        rate = args.rate or (sc.rate if sc.kind == "teleop" else 1000.0)
        duration = args.duration if args.duration is not None else sc.duration
        spec = ExperimentSpec(scenario=sc, device=args.device, rate=rate, duration=duration, miss_run_limit=args.miss_limit)
        session = Session(spec, Path(args.out or f"out/{sc.id}-realtime"),
                          WorkerConfig(law_wrapper=args.law_wrapper, libhd=args.libhd))
    except INPUT_ERRORS as exc:
        print(f"teletune run: {exc}", file=sys.stderr)
        return 2
    try:
        session.start()
    except DeviceUnavailable as exc:
        print(f"teletune run: {exc}", file=sys.stderr)
        return 2
    except WorkerError as exc:
        print(f"teletune run: {exc}", file=sys.stderr)
        return 1
    bar, progress = _progress_bar(f"{sc.id} (realtime, {args.device})", disable=args.json)
    it = session.layout.index("t")

    def on_rows(rows: np.ndarray) -> None:  # the recorder's thread: progress and live loop statistics
        progress(min(1.0, float(rows[-1, it]) / duration))
        if not args.json:
            bar.set_postfix_str(session.live.line(), refresh=False)

    session.on_rows.append(on_rows)
    with _stop_on_signals() as stop_asked:  # Ctrl-C / SIGTERM: a clean stop, samples kept
        while session.running and not stop_asked.is_set():
            for ev in session.pump():
                if isinstance(ev, msg.Fault | msg.Hold | msg.Rejected) and not args.json:
                    print(f"\n{ev.type}: {ev.model_dump(exclude={'type'})}", file=sys.stderr)
            stop_asked.wait(0.05)
        if stop_asked.is_set():
            session.stop()
    bar.close()
    summary = session.finish()
    if "error" in summary:
        print(f"teletune run: {summary['error']}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary))
    else:
        lp = summary["loop"]
        print(f"{sc.id} (realtime): {lp['ticks']} ticks at {lp['rate_hz']:.1f} Hz, missed {lp['missed_ticks']}, "
              f"wake late p99 {lp['wake_late_p99_us']:.1f} us, compute p99 {lp['compute_p99_us']:.1f} us; "
              f"files in {session.out}/")
    return 1 if session.failed else 0


@contextlib.contextmanager
def _stop_on_signals():
    """SIGINT and SIGTERM set the yielded event instead of raising KeyboardInterrupt wherever
    the main thread happens to be (in the middle of reading an event off the worker's pipe, a
    KeyboardInterrupt leaves the pipe mid-message and the next read hangs). A second signal
    gets the previous handler back: Ctrl-C twice interrupts as usual."""
    asked = threading.Event()
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, frame: Any) -> None:
        asked.set()
        for sig, h in previous.items():
            signal.signal(sig, h)

    for sig in previous:
        signal.signal(sig, handler)
    try:
        yield asked
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def _cmd_delay(args: argparse.Namespace) -> int:
    """The same teleoperation scenario over channels with several delays: delay.png and a table."""
    import numpy as np

    import scenarios
    from sim import SimulationError
    from sim.teleop import metrics, simulate_teleop
    from teletune.figures import delay_figure

    try:
        delays = [float(v) for v in args.delays.split(",")]
        sc = scenarios.load(args.scenario)
        if sc.kind != "teleop":
            raise scenarios.ScenarioError(f"{args.scenario} is not a teleoperation scenario (kind = teleop)")
        base = list(args.set or []) + ([f"duration={args.duration!r}"] if args.duration else [])
        variants = [scenarios.with_overrides(sc, [*base, f"channel.delay={d!r}", f"channel.jitter={args.jitter!r}",
                                                  f"channel.loss={args.loss!r}"]) for d in delays]
    except INPUT_ERRORS as exc:
        print(f"teletune delay: {exc}", file=sys.stderr)
        return 2
    runs: list[tuple[str, Any]] = []
    rows = []
    bar, progress = _progress_bar(f"{sc.id} delays", disable=args.json)
    for i, (d, v) in enumerate(zip(delays, variants, strict=True)):
        built = scenarios.build(v)
        assert isinstance(built, scenarios.TeleopSetup)

        def part(f: float, i: int = i) -> None:
            progress((i + f) / len(delays))

        res: Any = None
        try:
            res = simulate_teleop(built.teleop, built.q0, duration=built.duration, progress=part)
            err = None
        except SimulationError as exc:
            res, err = exc.result, str(exc)
        runs.append((f"delay {d * 1e3:g} ms", res))
        rows.append({"delay_s": d, "bounded": err is None and bool(np.all(np.isfinite(res.q))), "error": err,
                     **(metrics(res) if len(res.t) else {}), "channel": res.info.get("channel")})
    bar.close()
    out = Path(args.out or f"out/{sc.id}-delay")
    fig = delay_figure(runs, out, sc.id)
    summary = {"scenario": sc.id, "jitter_s": args.jitter, "loss": args.loss, "runs": rows, "files": [str(fig)]}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
    else:
        for r in rows:
            state = "bounded" if r["bounded"] else f"diverged ({r['error']})"
            print(f"delay {r['delay_s'] * 1e3:7.3g} ms: {state}, |x_E| max {r.get('xE_max', float('nan')):.3g} m")
        print(f"figure: {fig}")
    return 0


def _report(args: argparse.Namespace, summary: dict, out: Path, failed: Exception | None, line: str) -> int:
    """The end of a run: the error (samples kept), summary.json, the JSON or the one-line
    summary; exit code 1 when the run failed."""
    if failed is not None:
        summary["error"] = str(failed)
        print(f"teletune run: {failed} (the samples before it are written to {out}/)", file=sys.stderr)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    where = f"files in {out}/"
    if "figures" in summary:
        where += f" (figures being drawn in the background; {summary['figures']['done']} lists them when done)"
    print(json.dumps(summary) if args.json else f"{line}; {where}")
    return 1 if failed is not None else 0


def _write_outputs(res: Any, out: Path, figures: Any, mode: str) -> tuple[list[Path], dict[str, Any]]:
    """timeseries.csv and timeseries.mat of a run, and its figures as ``mode`` says (see
    :mod:`teletune.figure_job`); nothing when it has no samples. Returns the files written and
    what the summary says of figures being drawn in the background."""
    from teletune.figure_job import draw

    out.mkdir(parents=True, exist_ok=True)
    if res is None or not len(res.t):
        return [], {}
    files = [res.to_csv(out / "timeseries.csv"), res.to_mat(out / "timeseries.mat")]
    drawn = draw(mode, out, figures)
    return files + drawn.pop("files", []), drawn


def _figures_mode(args: argparse.Namespace) -> str:
    from teletune.figure_job import default_mode

    return args.figures or default_mode(args.json)


def _finite(text: str) -> float:
    """An argparse type: a finite number (NaN and infinity are refused, naming the value)."""
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r}: a finite number is needed")
    return v


def builtin_ids() -> list[str] | None:
    """The built-in scenario ids, from the package's folder without importing it (so a misspelt
    id is answered before the kernels and the models load); None where it cannot be found."""
    import importlib.util

    spec = importlib.util.find_spec("scenarios")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations))) / "builtin"
    return sorted(p.stem for p in folder.glob("*.toml"))


def _unknown_scenario(cmd: str, name: str) -> int | None:
    """Exit code 2 and the message when ``name`` is neither a file (it has a suffix) nor a
    built-in id (:func:`builtin_ids`); None when it may be one."""
    if Path(name).suffix:
        return None
    known = builtin_ids()
    if known is None or name in known:
        return None
    print(f"teletune {cmd}: unknown scenario {name!r}; built-in scenarios: {', '.join(known)}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teletune", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("robots", help="list the available robots")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_robots)
    p = sub.add_parser("demo", help="simulate a PD demo and write its figures")
    p.add_argument("--robot", default="omni")
    p.add_argument("--duration", type=_finite, default=8.0)
    p.add_argument("--out", default="out/demo")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_demo)
    p = sub.add_parser("scenarios", help="list the built-in thesis scenarios")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_scenarios)
    p = sub.add_parser("run", help="run one scenario and write its data and figures")
    p.add_argument("scenario", help="a built-in scenario id or a TOML file")
    p.add_argument("--set", action="append", metavar="PATH=VALUE", help="override, e.g. gains.Kr=5 (repeatable)")
    p.add_argument("--duration", type=_finite)
    p.add_argument("--mode", choices=["continuous", "sampled"])
    p.add_argument("--rate", type=_finite, help="law rate in sampled mode, or the loop rate with --realtime [Hz]")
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
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("delay", help="run a teleoperation scenario over delayed channels; figure delay.png")
    p.add_argument("scenario")
    p.add_argument("--delays", default="0,0.005,0.02,0.05", help="one-way delays [s], comma-separated")
    p.add_argument("--jitter", type=_finite, default=0.0, help="jitter [s] on top of each delay")
    p.add_argument("--loss", type=_finite, default=0.0, help="packet-loss probability")
    p.add_argument("--set", action="append", metavar="PATH=VALUE")
    p.add_argument("--duration", type=_finite)
    p.add_argument("--out", help="output folder (default out/ID-delay)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_delay)
    p = sub.add_parser("batch", help="run a batch of offline experiments (a sweep over a scenario) on local processes "
                       "or a Dask cluster")
    p.add_argument("file", help="the batch spec, TOML or JSON (scenarios.batch.BatchSpec)")
    p.add_argument("--backend", choices=("local", "dask"), default="local",
                   help="local: a process pool here (default); dask: the Dask distributed scheduler at --address")
    p.add_argument("--address", help="the Dask scheduler, e.g. tcp://127.0.0.1:8786 (with --backend dask)")
    p.add_argument("--workers", type=int, help="worker processes of the local backend (default: the CPU count)")
    p.add_argument("--out", help="output folder (default out/NAME)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_batch)
    p = sub.add_parser("omni", help="the PHANToM Omni on this machine")
    osub = p.add_subparsers(dest="omni_cmd", required=True)
    p = osub.add_parser("check", help="self-test with the device attached: calibration, the joint angles against "
                        "the model's kinematics (2.46), the torque signs")
    p.add_argument("--device", help="the device's name as OpenHaptics knows it (default: the default device)")
    p.add_argument("--libhd", help="path of libHD.so (default $TELETUNE_LIBHD, then the system's)")
    p.add_argument("--seconds", type=_finite, default=5.0, help="how long to read while you move the stylus (default 5)")
    p.add_argument("--torque", type=_finite, default=25.0, help="the test torque per joint [mN m] (default 25, at most 100)")
    p.add_argument("--yes", action="store_true", help="apply the test torques without asking (scripts)")
    p.add_argument("--no-torque", action="store_true", help="skip the torque test")
    p.add_argument("--wait", type=_finite, default=10.0, help="how long to wait for the calibration [s] (default 10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_omni_check)
    p = sub.add_parser("precompile", help="compile and cache every kernel (make install runs it; later runs start at once)")
    p.add_argument("--jobs", type=int, help="processes that compile at once (default: 2, or 1 on a single core)")
    p.add_argument("--progress-file", help="keep this JSON file up to date: done, total, the last unit, finished, "
                   "error (teletune serve --precompile shows it in /api/health)")
    p.add_argument("--only", action="append", metavar="KIND:ID",
                   help="compile only this job, loop:ID (a scenario's realtime loop) or offline:ID (repeatable; in "
                   "this process, in order; `make run` compiles the default study so while the rest installs)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_precompile)
    p = sub.add_parser("serve", help="the REST API, the store and the realtime worker, on the simulator by default")
    p.add_argument("--host", default="127.0.0.1", help="the address to bind (default 127.0.0.1; off loopback a token "
                   "is required)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--viser-port", type=int, default=8080, help="the 3D dashboard's port (always bound to 127.0.0.1)")
    p.add_argument("--no-dashboard", action="store_true", help="serve the REST API only, no 3D dashboard")
    p.add_argument("--dashboard-fps", type=_finite, default=60.0,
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
        code = _unknown_scenario(args.cmd, args.scenario)
        if code is not None:
            return code
    return int(args.func(args))


def _cmd_batch(args: argparse.Namespace) -> int:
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


def _cmd_omni_check(args: argparse.Namespace) -> int:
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


def _cmd_precompile(args: argparse.Namespace) -> int:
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
