"""The realtime loop's experiment on simulated devices, ticked in lockstep by a clock that never
misses (no sleeping), against the offline sampled simulator at the same rate: for every
built-in scenario the two are one computation, to rounding.

"To rounding" is derived, not set from one machine: the two are different compiled code (built
for the host's CPU, so FMA contraction and vector width differ from machine to machine), and
their roundoff grows as the path's conditioning lets it. So each comparison's bound is, per
sample and signal, ``30 N eps + 10 S(t)``: ``N eps`` for roundoff that accumulates at most
linearly over the N samples (30: a few operations' worth of it per step), and S(t) the spread
of the offline run itself when its initial state moves by 4 ulps (three seeded draws, the
largest divergence up to t, relative to the signal's scale). Near a kinematic singularity S
grows by orders of magnitude, and so does the bound; on a well-conditioned path the bound is
about 1e-11. (Measured on a 2-core AMD EPYC: the achieved differences stay below 0.12 of it in
every case.)

To compare like with like the offline run saturates the torque (the worker's safety always
does) and the worker's rate limit is set out of reach (the offline simulator has none); the
Omni's force-limit model is off on simulated devices by default. Everything else is the
worker's own: its plant integration (the scenario's method and step), the forward-Euler step
of the law's and the observer's states, the modelled operator and environment evaluated in
every plant step, the compiled ticks.
"""

import numpy as np
import pytest

import scenarios
from server.realtime.experiment import ExperimentSpec, build
from sim import simulate
from sim.teleop import simulate_teleop

# per scenario: the rate [Hz], the duration [s] and overrides. Chapter 4's thesis gains are far
# beyond what a 1 kHz zero-order hold holds (docs/model-notes.md): the loop rides the 0.3 N m
# saturation, whose clip turns 1e-15 differences into 1e-4 within 350 ticks, so the loops are
# compared with gains that 1 kHz holds (lambda_max(M^-1 K_r) T = 0.6).
CASES = {
    "ch3-adaptive": (1000.0, 2.0, {}),
    "ch3-adaptive-nullspace": (1000.0, 2.0, {}),
    "ch3-emk": (1000.0, 2.0, {}),
    "ch3-emk-nullspace": (1000.0, 2.0, {}),
    "ch4-extended-adaptive": (1000.0, 2.0, {"dt": 1e-4, "gains.alpha": 5.0, "gains.Kr": 0.5}),
    "ch4-extended-adaptive-1khz": (1000.0, 2.0, {}),  # its own gains: 1 kHz holds them
    "ch5-robust": (1000.0, 3.0, {}),
    "ch6-ofb": (1000.0, 3.0, {}),
    "ch6-ofb-gravity": (1000.0, 3.0, {}),
    "ch7-teleop": (None, 3.0, {}),
    "ch7-teleop-offset": (None, 3.0, {}),
    # at 6.85 s ch8's master crosses a kinematic singularity (cond(J_1) goes up to 3e3 and back):
    # the law inverts J_1 there, and two correct computations part by 5e-8; so the 1 kHz run is
    # compared up to it, and the 100 Hz run, which agrees to 2e-12 through it, into the wall
    "ch8-teleop-redundant": (None, 6.8, {}),
    "ch8-teleop-redundant-100hz": (None, 12.0, {}),
}


def test_every_built_in_scenario_has_a_case():
    assert sorted(CASES) == scenarios.available()


def _lockstep(sc, rate, n):
    exp = build(ExperimentSpec(scenario=sc, rate=rate, torque_rate=1e12))
    T = 1.0 / rate
    rows = np.array([exp.tick(k, k * T, T if k else 0.0, (0.0, k * T, 0, 0)).copy() for k in range(n)])
    return exp, rows


EPS = np.finfo(float).eps


def _rel(a, b):
    """Per sample, the largest difference of a and b relative to the scale of b (k,)."""
    a, b = np.asarray(a, float).reshape(len(b), -1), np.asarray(b, float).reshape(len(b), -1)
    scale = np.maximum(np.abs(b).max(axis=0), 1e-6)  # a floor [SI] for signals that stay ~0 (x_E of ch7-teleop)
    return (np.abs(a - b) / scale).max(axis=1) if a.size else np.zeros(len(b))


def _bounds(off, run, q0, pairs_of, seeds=3):
    """Per signal, the bound of the module docstring: 30 N eps + 10 S(t), S the spread of
    ``run`` (an offline run from an initial joint state; ``off`` is its run from q0) over
    ``seeds`` draws of q0 moved by 4 ulps, as the largest divergence up to each sample.
    ``pairs_of(result)`` lists (name, signal)."""
    ref = dict(pairs_of(off))
    n = len(next(iter(ref.values())))
    spread = {name: np.zeros(n) for name in ref}
    rng = np.random.default_rng(0)
    for _ in range(seeds):
        moved = dict(pairs_of(run(q0 * (1.0 + 4 * EPS * rng.choice([-1.0, 1.0], size=q0.shape)))))
        for name in ref:
            spread[name] = np.maximum(spread[name], _rel(moved[name], ref[name]))
    return {name: 30 * n * EPS + 10 * np.maximum.accumulate(sp) for name, sp in spread.items()}


def _close(a, b, name, tol):
    """a equals b within ``tol`` (per sample, relative to b's scale)."""
    d = _rel(a, b)
    worst = int(np.argmax(d / tol))
    assert d[worst] <= tol[worst], f"{name}: {d[worst]:.2e} relative at sample {worst}, bound {tol[worst]:.2e}"


def _arm_pairs(r):
    return [("q", r.q), ("qd", r.qd), ("tau", r.tau), ("tau_cmd", r.tau_cmd), ("z", r.z), ("xd", r.ref)]


def _teleop_pairs(r):
    out = [("q", r.q), ("qd", r.qd), ("tau", r.tau), ("tau_cmd", r.tau_cmd), ("x", r.x), ("xE", r.diag["xE"]),
           ("f_env", r.diag["f_env"]), ("E_op", r.diag["E_op"]), ("E_env", r.diag["E_env"])]
    if "tau_f_hat" in r.diag:
        out.append(("tau_f_hat", r.diag["tau_f_hat"]))
    return out


@pytest.mark.parametrize("sid", list(CASES))
def test_the_realtime_loop_in_lockstep_is_the_offline_sampled_run(sid):
    rate, duration, sets = CASES[sid]
    sc = scenarios.with_overrides(scenarios.load(sid), {"options.saturate": True, "duration": duration, **sets})
    built = scenarios.build(sc)
    if isinstance(built, scenarios.TeleopSetup):
        rate = sc.rate

        def run(q0):
            return simulate_teleop(built.teleop, q0, duration=duration)

        pairs_of = _teleop_pairs
    else:
        kw = built.sim_kwargs()
        kw.update(mode="sampled", rate=rate, duration=duration)

        def run(q0):
            return simulate(built.plant, built.law, q0, built.qd0, **kw)

        pairs_of = _arm_pairs
    off = run(built.q0)
    exp, rows = _lockstep(sc, rate, len(off.t))
    assert len(rows) == round(duration * rate) + 1
    tol = _bounds(off, run, built.q0, pairs_of)
    for name, ref in pairs_of(off):
        _close(exp.layout.block(rows, name), ref, name, tol[name])
    if sid == "ch8-teleop-redundant-100hz":
        assert np.abs(off.diag["f_env"]).max() > 1e-3  # the comparison includes the contact (from 7.5 s)


def test_a_changed_plant_runs_in_the_worker_as_offline_and_the_law_keeps_its_model():
    """ch3-emk-nullspace on a plant 20 % heavier in p1 and p4, with friction the law does not
    know: the worker's sim device integrates the changed arm (lockstep equals the offline
    sampled run to rounding), and the law keeps the nominal model, so its tracking error differs
    from the nominal plant's by far more than that."""
    sets = {"options.saturate": True, "duration": 2.0, "plant.scale.p1": 1.2, "plant.scale.p4": 1.2,
            "plant.friction": [0.01, 0.01, 0.01]}
    sc = scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), sets)
    built = scenarios.build(sc)
    assert built.plant is not built.robot and built.law.robot is built.robot
    assert built.plant.phi_dyn[0] == pytest.approx(1.2 * built.robot.phi_dyn[0], rel=1e-15)
    assert built.plant.phi_dyn[1] == built.robot.phi_dyn[1]
    kw = built.sim_kwargs()
    kw.update(mode="sampled", rate=1000.0)

    def run(q0):
        return simulate(built.plant, built.law, q0, built.qd0, **kw)

    off = run(built.q0)
    exp, rows = _lockstep(sc, 1000.0, len(off.t))
    tol = _bounds(off, run, built.q0, _arm_pairs)
    np.testing.assert_array_equal(exp.device.robot.phi_dyn, built.plant.phi_dyn)  # the worker's own build
    np.testing.assert_array_equal(exp.device.robot.fd, [0.01, 0.01, 0.01])
    np.testing.assert_array_equal(exp.law.robot.phi_dyn, built.robot.phi_dyn)
    for name, ref in [("q", off.q), ("qd", off.qd), ("tau", off.tau), ("z", off.z)]:
        _close(exp.layout.block(rows, name), ref, name, tol[name])
    nominal = simulate(built.robot, built.law, built.q0, built.qd0, **kw)
    apart = np.abs(off.diag["e"] - nominal.diag["e"]).max()
    print(f"the changed plant's tracking error differs from the nominal one's by up to {apart:.2e} m")
    assert apart > 1e-5  # the law did not get the plant's parameters (measured 3e-4 m)


SLAVE_PLANT = {"plant.slave.scale.p1": 1.2, "plant.slave.scale.l1": 1.05, "plant.slave.friction": [0.01, 0.01, 0.01]}
MASTER_PLANT = {"plant.master.scale.k4": 1.2, "plant.master.friction": [0.002, 0.002]}


# The slave changed: the whole run, through the contact (from 8.0 s). The master's path passes
# near a kinematic singularity at 7.36 s (cond(J_1) = 5e3 at the sample; the law inverts J_1),
# where two correct computations part by 1e-8 (1.1e-9 on one CPU, 1.34e-8 on another): the
# derived bound (module docstring) follows that, about 2e-7 there. Both changed: up to 7.3 s,
# before the heavier master's path crosses the singularity at 7.40 s (cond(J_1) = 1e4).
@pytest.mark.parametrize("sets, duration", [(SLAVE_PLANT, 12.0), ({**SLAVE_PLANT, **MASTER_PLANT}, 7.3)],
                         ids=["slave", "master-and-slave"])
def test_a_changed_teleop_plant_runs_in_the_worker_as_offline_and_the_law_keeps_its_models(sets, duration):
    """ch8 at 100 Hz (force observer, virtual coupling, wall) with a slave 20 % heavier in p1,
    its first link 5 % longer, and a master 20 % heavier in k4, all with friction the law does
    not know: the worker's sim devices integrate the changed arms (lockstep equals the offline
    run to rounding, through the contact), the walls act on the true slave, and the law and the
    observer keep the nominal models, so the run differs from the nominal plant's."""
    sc = scenarios.with_overrides(scenarios.load("ch8-teleop-redundant-100hz"),
                                  {"options.saturate": True, "duration": duration, **sets})
    built = scenarios.build(sc)
    pair, arms = built.robot, built.plant
    assert arms is not pair and built.law.robot is pair and built.teleop.observer.robot is pair.master
    assert arms.slave.phi_dyn[0] == pytest.approx(1.2 * pair.slave.phi_dyn[0], rel=1e-15)
    assert arms.slave.phi_kin[0] == pytest.approx(1.05 * pair.slave.phi_kin[0], rel=1e-15)
    assert arms.slave.phi_dyn[1] == pair.slave.phi_dyn[1]
    def run(q0):
        return simulate_teleop(built.teleop, q0, duration=duration)

    off = run(built.q0)
    exp, rows = _lockstep(sc, sc.rate, len(off.t))
    tol = _bounds(off, run, built.q0, _teleop_pairs)
    assert exp._fast is not None  # the compiled tick
    np.testing.assert_array_equal(exp.slave.robot.phi_kin, arms.slave.phi_kin)  # the worker's own build
    np.testing.assert_array_equal(exp.law.robot.slave.phi_kin, pair.slave.phi_kin)
    if "plant.master.friction" in sets:
        assert arms.master.phi_dyn[0] == pytest.approx(1.2 * pair.master.phi_dyn[0], rel=1e-15)  # k4: omni_2d's first
        np.testing.assert_array_equal(exp.master.robot.fd, [0.002, 0.002])
        np.testing.assert_array_equal(exp.law.robot.master.fd, pair.master.fd)
    for name, ref in [("q", off.q), ("qd", off.qd), ("tau", off.tau), ("x", off.x), ("xE", off.diag["xE"]),
                      ("f_env", off.diag["f_env"]), ("E_env", off.diag["E_env"]), ("tau_f_hat", off.diag["tau_f_hat"])]:
        _close(exp.layout.block(rows, name), ref, name, tol[name])
    if duration > 7.5:
        assert np.abs(off.diag["f_env"]).max() > 1e-3  # the contact is in the comparison
    # the recorded slave position is the true arm's: its forward kinematics, not the law's model's
    q2 = off.q[-1, 2:]
    np.testing.assert_allclose(off.x[-1, 2:], arms.slave.fk(q2), rtol=0, atol=1e-12)
    assert np.abs(arms.slave.fk(q2) - pair.slave.fk(q2)).max() > 1e-3
    nominal = simulate_teleop(scenarios.build(scenarios.with_overrides(sc, {"plant": {}})).teleop, built.q0,
                              duration=duration)
    apart = np.abs(off.q - nominal.q).max()
    print(f"the changed plant's joints differ from the nominal one's by up to {apart:.2e} rad")
    assert apart > 1e-3


def test_a_changed_plant_is_refused_by_name_where_it_cannot_apply():
    sc = scenarios.load("ch3-emk-nullspace")
    with pytest.raises(scenarios.ScenarioError, match=r"plant.scale.k1: planar_rrr has no parameter 'k1'.*p1, p2"):
        scenarios.with_overrides(sc, {"plant.scale.k1": 1.1})
    with pytest.raises(scenarios.ScenarioError, match=r"plant.friction: give 3 coefficients"):
        scenarios.with_overrides(sc, {"plant.friction": [0.1]})
    with pytest.raises(scenarios.ScenarioError, match=r"plant.scale.p1"):
        scenarios.with_overrides(sc, {"plant.scale.p1": -1.0})  # a factor must be > 0
    with pytest.raises(scenarios.ScenarioError, match=r"plant.scale.p1"):
        scenarios.with_overrides(sc, {"plant.scale.p1": float("nan")})
    changed = scenarios.with_overrides(sc, {"plant.scale.p1": 1.1})
    with pytest.raises(ValueError, match=r"scenario.plant = .*device = 'omni' is a real arm"):
        ExperimentSpec(scenario=changed, device="omni")
    tele = scenarios.load("ch7-teleop")
    with pytest.raises(scenarios.ScenarioError, match=r"plant.slave.scale.p1: omni has no parameter 'p1'.*k1, k2"):
        scenarios.with_overrides(tele, {"plant.slave.scale.p1": 1.1})
    with pytest.raises(scenarios.ScenarioError, match=r"plant.master.friction: give 3 coefficients"):
        scenarios.with_overrides(tele, {"plant.master.friction": [0.1]})
    with pytest.raises(scenarios.ScenarioError, match=r"plant.wrist"):
        scenarios.with_overrides(tele, {"plant.wrist.scale.k1": 1.1})
    # on a real master only the simulated slave may change
    with pytest.raises(ValueError, match=r"scenario.plant.master = .*device = 'omni' is a real arm"):
        ExperimentSpec(scenario=scenarios.with_overrides(tele, {"plant.master.scale.k1": 1.1}), device="omni")
    spec = ExperimentSpec(scenario=scenarios.with_overrides(tele, {"plant.slave.scale.k1": 1.1}), device="omni")
    assert spec.scenario.plant.slave.scale == {"k1": 1.1}


def test_ch5_converges_in_the_worker_with_missed_ticks():
    """ch5-robust with 1 tick in 100 missed (runs of 1-5, seeded): the arm still tracks, |e| <
    1e-3 at 10 s (issue 11: it ended at 0.11 m before, with the Omni's force-limit model on
    the simulated arm starving its gravity compensation)."""
    exp = build(ExperimentSpec(scenario="ch5-robust"))
    rng = np.random.default_rng(5)
    T, k, prev, missed, rows = 1e-3, 0, -1, 0, []
    while k < 10_000:
        dt = (k - prev) * T if prev >= 0 else 0.0
        rows.append(exp.tick(k, k * T, dt, (0.0, k * T, missed, 0)).copy())
        prev = k
        if rng.random() < 0.01:
            skip = int(rng.integers(1, 6))
            k += 1 + skip
            missed += skip
        else:
            k += 1
    rows = np.array(rows)
    e = np.linalg.norm(exp.layout.block(rows, "diag.e"), axis=1)
    assert missed > 150  # about 1 % of 10 000 deadlines, in runs of up to 5
    assert e[-1] < 1e-3 and e.max() < 0.01


@pytest.mark.parametrize("compiled", [True, False], ids=["serial", "pinocchio"])
def test_a_urdf_arm_in_lockstep_is_the_offline_sampled_run(compiled):
    """examples/scenarios/ch3-panda-pose.toml, the Panda's 6-D pose. On its compiled chain
    (robots.serial) the worker runs the compiled tick at 1 kHz with the example's gains; through
    pinocchio (robot_options.compiled = false) its Python tick runs the law's NumPy reference
    and the simulated device steps the plant through pinocchio, at 100 Hz (K_r scaled to the
    rate: lambda_max(M^-1 K_r) T = 0.28, as the example's at 1 kHz). Either way the lockstep
    loop is the offline sampled run, to the bound of the module docstring."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch3-panda-pose.toml"
    base = scenarios.load(str(path))
    kr = list(base.gains["Kr"]) if compiled else [k / 10 for k in base.gains["Kr"]]
    rate, duration = (1000.0, 0.5) if compiled else (100.0, 0.5)
    sc = scenarios.with_overrides(base, {"options.saturate": True, "duration": duration, "gains.Kr": kr,
                                         "robot_options.compiled": compiled})
    built = scenarios.build(sc)
    assert (built.robot.model_id >= 0) == compiled and built.law.zoh_number(built.q0, rate) < 0.35
    kw = built.sim_kwargs()
    kw.update(mode="sampled", rate=rate, duration=duration)

    def run(q0):
        return simulate(built.plant, built.law, q0, built.qd0, **kw)

    off = run(built.q0)
    assert off.info["engine"] == ("compiled" if compiled else "python")
    exp, rows = _lockstep(sc, rate, len(off.t))
    assert exp.fast_ready(0.0) is compiled  # the compiled tick, or the Python tick
    tol = _bounds(off, run, built.q0, _arm_pairs)
    for name, ref in _arm_pairs(off):
        _close(exp.layout.block(rows, name), ref, name, tol[name])
    assert np.abs(off.q[-1] - off.q[0]).max() > 0.01  # it moved


def test_the_omni_and_a_panda_in_lockstep_are_the_offline_run():
    """examples/scenarios/ch8-omni-panda.toml for 1.6 s, its table raised to 1.3 mm under the
    hand's start so that the run reaches the contact: the teleoperation law on the Panda's
    compiled chain (robots.serial) runs the worker's compiled tick (the law, the Panda's plant,
    the force observer, the table and the virtual coupling in the plant steps), and in lockstep
    it is the offline run, to the bound of the module docstring."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch8-omni-panda.toml"
    duration = 1.6
    base = scenarios.load(str(path))
    table = {**base.walls[0].model_dump(mode="json"), "center": [0.45, 0.0, 0.2855]}  # its top at z = 0.4855 m
    sc = scenarios.with_overrides(base, {"duration": duration, "walls": [table]})
    built = scenarios.build(sc)
    assert built.teleop.pair.slave.model_id >= 0

    def run(q0):
        return simulate_teleop(built.teleop, q0, duration=duration)

    off = run(built.q0)
    exp, rows = _lockstep(sc, sc.rate, len(off.t))
    assert exp.fast_ready(0.0)  # the compiled tick
    tol = _bounds(off, run, built.q0, _teleop_pairs)
    for name, ref in _teleop_pairs(off):
        _close(exp.layout.block(rows, name), ref, name, tol[name])
    assert np.abs(off.diag["f_env"]).max() > 0.1  # the comparison includes the contact
