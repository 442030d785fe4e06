"""``teletune run``, ``demo`` and ``delay``: a scenario offline, in the realtime worker, or a
teleoperation over delayed channels, with its files, figures and summary."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np  # imported where used: a name error answers before numpy loads

from .cli_common import INPUT_ERRORS, figures_mode, progress_bar


def cmd_demo(args: argparse.Namespace) -> int:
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
    bar, progress = progress_bar(f"simulating {robot.name}", disable=args.json)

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


def cmd_run(args: argparse.Namespace) -> int:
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
    from sim import simulate

    robot, law, kw = built.robot, built.law, built.sim_kwargs()
    if kw["mode"] == "sampled":
        warn = sampled_gain_warning(robot, law, built.q0, float(kw["rate"]))
        if warn:
            print(warn, file=sys.stderr)
    bar, progress = progress_bar(sc.id, disable=args.json)

    ran = _under_bar(bar, lambda: simulate(built.plant, law, built.q0, built.qd0, progress=progress, **kw))
    if ran is None:
        return 2
    res, failed, wall = ran
    out = Path(args.out or f"out/{sc.id}")

    def figures() -> list[Path]:  # matplotlib is loaded only for a run that has figures to draw
        from teletune.figures import task_figures

        return task_figures(res, out, sc.id, law)

    files, drawing = _write_outputs(res, out, figures, figures_mode(args))
    summary = arm_summary(sc, res, wall, law)
    summary["files"] = [str(f) for f in files]
    summary.update(drawing)
    for eq in ("5.22", "5.23"):
        c = summary.get("gain_conditions", {}).get(eq)
        if c is not None and not c["holds"] and not args.json:
            print(f"note: gain condition ({eq}) does not hold: {c}", file=sys.stderr)
    u = "m" if set(robot.task_units) <= {"m"} else "(m and rad: a pose task's norm)"
    return _report(args, summary, out, failed,
                   f"{sc.id}: e_final {summary['e_final']:.3g} {u}, e_max {summary['e_max']:.3g} {u}, "
                   f"tau_max {summary['tau_max']:.3g} N m, {summary['steps']} steps in {summary['wall_time_s']:.2f} s")


ZOH_WARN = 1.5


def _run_teleop(args: argparse.Namespace, sc: Any, built: Any) -> int:
    from scenarios.run import teleop_summary

    # on the realtime worker's compiled loop where it applies, else the Python loop
    from server.realtime.offline import simulate_teleop

    setup, law = built.teleop, built.law
    zoh0 = law.zoh_number(built.q0, setup.rate)
    if zoh0 > ZOH_WARN:  # on stderr, with or without --json
        print(f"warning: lambda_max(Mbar_E^-1 K_v) T = {zoh0:.3g} > {ZOH_WARN} at {setup.rate:g} Hz at the start: "
              f"the sampled loop is near or beyond what a zero-order hold can hold; expect divergence. "
              f"Lower K_v or raise the rate.", file=sys.stderr)
    bar, progress = progress_bar(sc.id, disable=args.json)
    ran = _under_bar(bar, lambda: simulate_teleop(sc, built, progress=progress))
    if ran is None:
        return 2
    res, failed, wall = ran
    out = Path(args.out or f"out/{sc.id}")

    def figures() -> list[Path]:
        from teletune.figures import teleop_figures

        return teleop_figures(res, out, sc.id, setup)

    files, drawing = _write_outputs(res, out, figures, figures_mode(args))
    summary = teleop_summary(sc, res, wall, built)
    summary["files"] = [str(f) for f in files]
    summary.update(drawing)
    g = summary["g_final"]
    return _report(args, summary, out, failed,
                   f"{sc.id}: |x_E| final {summary['xE_final']:.3g} m, rms {summary['xE_rms']:.3g} m, "
                   f"g final {'-' if g is None else f'{g:.3g}'}, contact force max {summary['f_contact_max']:.3g} N, "
                   f"energy in: operator {summary['energy_operator']:.3g} J, environment {summary['energy_environment']:.3g} J; "
                   f"{summary['steps']} samples in {wall:.2f} s")


def _under_bar(bar: Any, run: Any) -> tuple[Any, Exception | None, float] | None:
    """``run()`` under its progress bar: (the result, the SimulationError that cut it short or
    None, the wall time [s]); None when the run was refused (the message printed, exit code 2).
    The bar is closed either way (one left open leaves its line without a newline)."""
    from sim import SimulationError

    t0 = time.perf_counter()
    try:
        return run(), None, time.perf_counter() - t0
    except SimulationError as exc:
        return exc.result, exc, time.perf_counter() - t0
    except ValueError as exc:
        bar.leave = False  # a refused run leaves no bar behind
        bar.close()
        print(f"teletune run: {exc}", file=sys.stderr)
        return None
    finally:
        bar.close()


def _check_tick_budget(sc: Any, spec: Any) -> None:
    """A URDF arm's Python tick must fit in the loop's period (:mod:`server.realtime.budget`);
    the closed-form arms run a compiled tick and are not timed."""
    from scenarios.robot_sizes import known

    names = [sc.robot] if sc.kind == "arm" else [sc.master, sc.slave]
    if all(name in known() for name in names):
        return
    import scenarios
    from server.realtime.budget import check_rate

    check_rate(sc.kind, scenarios.build(sc), spec.device, float(spec.rate), spec)


def _run_realtime(args: argparse.Namespace) -> int:
    """``teletune run ID --realtime``: the scenario in the realtime worker, against a device,
    through a :class:`server.realtime.session.Session`."""

    from server.realtime import messages as msg
    from server.realtime.devices import DeviceUnavailable
    from server.realtime.session import Session
    from server.realtime.spec import ExperimentSpec, WorkerConfig
    from server.realtime.worker import WorkerError

    # bad input, and a device the scenario cannot run on (the parent's build opens none, but checks it)
    refused: tuple[type[Exception], ...] = (*INPUT_ERRORS, DeviceUnavailable)
    try:
        sc = _load(args, [])
        rate = args.rate or (sc.rate if sc.kind == "teleop" else 1000.0)
        duration = args.duration if args.duration is not None else sc.duration
        spec = ExperimentSpec(scenario=sc, device=args.device, rate=rate, duration=duration, miss_run_limit=args.miss_limit)
        _check_tick_budget(sc, spec)
        session = Session(spec, Path(args.out or f"out/{sc.id}-realtime"),
                          WorkerConfig(law_wrapper=args.law_wrapper, libhd=args.libhd))
    except refused as exc:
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
    bar, progress = progress_bar(f"{sc.id} (realtime, {args.device})", disable=args.json)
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


def cmd_delay(args: argparse.Namespace) -> int:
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
    bar, progress = progress_bar(f"{sc.id} delays", disable=args.json)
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


__all__ = ["ZOH_WARN", "cmd_delay", "cmd_demo", "cmd_run", "sampled_gain_warning"]
