"""Teleoperation runs (sim.teleop): compiled law, walls at the plant step, channel, energy,
the Chapter 7-8 scenarios."""

import itertools

import numpy as np
import pytest

import scenarios
from controllers.passive_decomposition import PassiveDecompositionLaw
from robots import get_robot
from robots.pair import PairRobot
from sim import SimOptions, SimulationError, plant_kernels, simulate
from sim.channel import Channel, ChannelError
from sim.environment import Box, Environment, HalfSpace
from sim.operator import SinusoidalForces, TaskMapping, VirtualCoupling
from sim.plant import HardStops, Plant
from sim.teleop import Teleop, metrics, simulate_teleop


def _rot(k, a):
    R = np.eye(k)
    R[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return R


@pytest.mark.parametrize("arms", [("omni", "omni"), ("omni_2d", "planar_rrr")])
@pytest.mark.parametrize("projector", ["thesis", "dynamic"])
def test_compiled_law_equals_the_numpy_reference(arms, projector):
    pair = PairRobot(get_robot(arms[0]), get_robot(arms[1]))
    k = pair.master.m
    rng = np.random.default_rng(3)
    for mapping in (None, TaskMapping(rng.normal(size=k) * 0.1, _rot(k, 0.4), 1.7)):
        law = PassiveDecompositionLaw(pair, {"Kv": 12.0, "Kp": 17.0, "K_null": 0.8}, projector=projector, mapping=mapping)
        assert law.compiled
        for _ in range(5):
            q = rng.uniform(pair.limits.q_min + 0.1, pair.limits.q_max - 0.1)
            qd, ref = rng.normal(size=pair.n), rng.normal(size=(1, pair.n)) * 0.01
            a = law.compute(0.0, q, qd, ref, np.zeros(0))
            b = law.reference_compute(0.0, q, qd, ref, np.zeros(0))
            assert np.abs(a.tau - b.tau).max() <= 1e-10 * np.abs(b.tau).max()
            for key in b.diag:
                assert np.allclose(a.diag[key], b.diag[key], rtol=1e-9, atol=1e-12), key


def test_mapping_enters_x_E():
    pair = PairRobot(get_robot("omni_2d"), get_robot("planar_rrr"))
    q = np.array([0.55, 0.43, 0.0, 1.57, 1.57])
    xm, xs = pair.master.fk(q[:2]), pair.slave.fk(q[2:])
    law = PassiveDecompositionLaw(pair, mapping=TaskMapping.coordinating(xm, xs, scale=2.0))
    assert np.allclose(law.task_error(q), 0.0, atol=1e-15)
    out = law.compute(0.0, q, np.zeros(5), np.zeros((1, 5)), np.zeros(0))
    assert np.allclose(out.diag["xE"], 0.0, atol=1e-15)
    q2 = q.copy()
    q2[0] += 0.01  # move the master: x_E = 2 J_1 dq to first order
    assert np.allclose(law.task_error(q2), 2.0 * pair.master.jacobian(q[:2]) @ [0.01, 0.0], atol=2e-5)


# -- walls and couplings at the plant step ---------------------------------------------------


def _walls(robot):
    env = Environment(robot)
    x = robot.fk(np.array([0.0, 1.5, 1.5]))
    env.add("floor", HalfSpace(stiffness=80.0, damping=1.5, point=x + np.array([0.0, 0.01]), normal=[0.0, 1.0]))
    env.add("block", Box(stiffness=50.0, damping=0.5, center=x + np.array([0.03, 0.0]), half=[0.02, 0.05]))
    return env


def test_compiled_element_forces_equal_the_wall_classes():
    r = get_robot("planar_rrr")
    env = _walls(r)
    for w in env.walls.values():
        w.armed = True
    W = env.pack()
    rng = np.random.default_rng(4)
    hits = 0
    for _ in range(200):
        q = np.array([0.0, 1.5, 1.5]) + rng.normal(size=3) * 0.05
        qd = rng.normal(size=3)
        tau_c, f, _ = plant_kernels.elements_torque(r.model_id, r.P, q, qd, W.copy(), 0)
        tau_py = env.joint_torque(0.0, q, qd)
        assert np.allclose(tau_c, tau_py, rtol=1e-12, atol=1e-15)
        hits += bool(np.any(f != 0))
    assert 20 < hits < 200  # the states reach the walls (176 of 200), and some leave them
    # at rest at q0 the end-effector is 1 cm into the floor and clear of the box: 80 N/m x 1 cm up
    _, f0, _ = plant_kernels.elements_torque(r.model_id, r.P, np.array([0.0, 1.5, 1.5]), np.zeros(3), W.copy(), 0)
    assert np.allclose(f0, [[0.0, 0.8], [0.0, 0.0]], rtol=1e-12, atol=1e-15)


def test_python_and_compiled_plant_with_elements_agree():
    r = get_robot("planar_rrr")
    env = _walls(r)
    cp = VirtualCoupling(r, r.fk(np.array([0.0, 1.5, 1.5])) + np.array([0.01, -0.03]), 5.0, 0.2)
    rows = np.vstack([env.pack(), cp.row()])
    y0 = np.array([0.0, 1.45, 1.45, 0.0, 0.0, 0.0])
    out = []
    for compiled in (True, False):
        p = Plant(r, HardStops())
        p.compiled = compiled
        y, W, acc = y0.copy(), rows.copy(), np.zeros(2)
        assert p.steps_elements(y, np.zeros(3), 1e-3, 300, "rk4", W, acc) == (0, -1)
        out.append((y, W, acc))
    assert np.allclose(out[0][0], out[1][0], rtol=1e-11, atol=1e-13)
    assert np.allclose(out[0][2], out[1][2], rtol=1e-10, atol=1e-15)
    assert np.array_equal(out[0][1][:, 2], out[1][1][:, 2])  # same arming


def test_wall_energy_bookkeeping_and_bounce_at_the_plant_step():
    """An unactuated arm thrown onto an undamped wall: the only external work is the wall's, so
    E_env equals the change of kinetic energy at every instant, and after the bounce the
    energy is back (a conservative wall, integrated at the plant step)."""
    from controllers import ZeroTorque

    r = get_robot("planar_rrr")
    q0 = np.array([0.0, 1.5, 1.5])
    qd0 = np.array([0.0, 0.0, -0.6])
    x0 = r.fk(q0)
    J = r.jacobian(q0)
    env = Environment(r)
    env.add("wall", HalfSpace(stiffness=40.0, damping=0.0, point=x0 + 0.004 * (J @ qd0) / np.linalg.norm(J @ qd0) * 2,
                              normal=-(J @ qd0) / np.linalg.norm(J @ qd0)))
    res = simulate(r, ZeroTorque(r), q0, qd0, duration=0.4, dt=1e-4, mode="sampled", rate=1000.0,
                   options=SimOptions(method="rk4"), environment=env)
    ke = np.array([0.5 * qd @ r.mass(q) @ qd for q, qd in zip(res.q, res.qd, strict=True)])
    f = np.linalg.norm(res.diag["f_env"], axis=1)
    assert f.max() > 0.01  # it did hit the wall
    assert f[-1] == 0.0  # and left it
    assert abs(ke[-1] - ke[0]) <= 1e-4 * ke[0]
    assert abs(res.info["energy_environment"] - (ke[-1] - ke[0])) <= 1e-4 * ke[0]


# -- the channel ------------------------------------------------------------------------------


def test_channel_constant_delay_and_hold():
    ch = Channel(delay=0.005)
    got = []
    for k in range(20):
        t = k * 1e-3
        ch.send(t, k)
        got.append(ch.receive(t))
    assert got[4] == (None, float("inf"))
    assert got[5][0] == 0 and got[19][0] == 14
    assert got[19][1] == pytest.approx(0.005)


def test_channel_jitter_and_loss_are_seeded_and_never_go_back_in_time():
    def run(seed):
        ch = Channel(delay=0.01, jitter=0.004, loss=0.2, seed=seed)
        seq = []
        for k in range(5000):
            t = k * 1e-3
            ch.send(t, k)
            seq.append(ch.receive(t)[0])
        return ch, seq

    ch, a = run(7)
    _, b = run(7)
    _, c = run(8)
    assert a == b and a != c
    vals = [v for v in a if v is not None]
    assert all(x <= y for x, y in itertools.pairwise(vals))  # newest by send time only
    assert ch.stats.lost / ch.stats.sent == pytest.approx(0.2, abs=0.02)
    assert 0.010 <= ch.stats.max_age_s  # at least the constant delay
    assert ch.stats.discarded > 0  # jitter reorders packets; the overtaken ones are dropped


@pytest.mark.parametrize("field,value", [("delay", -1.0), ("jitter", float("nan")), ("loss", 1.0), ("loss", "x")])
def test_channel_bad_values_name_the_field(field, value):
    with pytest.raises(ChannelError, match=field):
        Channel(**{field: value})


# -- runs ---------------------------------------------------------------------------------


def _run(sid, sets=(), duration=None):
    sc = scenarios.load(sid)
    if sets or duration:
        sc = scenarios.with_overrides(sc, [*sets, *([f"duration={duration}"] if duration else [])])
    b = scenarios.build(sc)
    return b, simulate_teleop(b.teleop, b.q0, duration=b.duration)


def test_ch7_offset_coordinates_and_is_passive():
    _, res = _run("ch7-teleop-offset")
    xn = res.diag["xE_norm"]
    assert xn[0] == pytest.approx(0.0362, abs=5e-4)
    assert xn[-1] < 1e-8  # x_E -> 0 (7.14)
    # passivity of the teleoperator at its two ports: the energy the operator and the
    # environment put in is never below minus the initial storage 1/2 Kp |x_E(0)|^2
    V0 = 0.5 * 20.0 * xn[0] ** 2
    assert np.all(res.diag["E_op"] + res.diag["E_env"] >= -V0)
    assert abs(res.diag["E_op"][-1]) > 1e-5  # the ports did exchange energy


def test_ch7_over_a_delayed_lossy_channel_stays_bounded_and_is_reproducible():
    sets = ["channel.delay=0.05", "channel.jitter=0.005", "channel.loss=0.1", "channel.seed=3"]
    _, a = _run("ch7-teleop-offset", sets, duration=4)
    _, b = _run("ch7-teleop-offset", sets, duration=4)
    assert np.array_equal(a.q, b.q)
    tail = a.diag["xE_norm"][a.t > 3.0]
    assert tail.max() < 1e-3  # bounded, and well below x_E(0) = 3.6 cm
    assert tail.max() > 1e-8  # but the delay leaves a residual that the ideal channel does not
    assert a.info["channel"]["to_slave"]["lost"] > 0
    assert a.diag["age_to_slave"].max() >= 0.05


def test_ch8_redundant_slave_pushed_into_the_wall():
    b, res = _run("ch8-teleop-redundant")
    m = metrics(res)
    assert m["xE_final"] < 2e-4  # coordinated
    assert m["g_final"] < 1e-6  # the sub-task theta_2.2 = theta_2.3 is met (Figure 8.5)
    assert m["f_contact_max"] > 1e-3  # the slave pressed on the surface
    x2 = res.x[:, 2:]
    wall = b.teleop.environment.walls["surface"]
    top = wall.center[1] + wall.half[1]
    assert x2[-1, 1] < top - 0.003  # still in contact at the end, a few mm in
    assert x2[:, 1].min() > top - 0.03  # and never deep
    # the observer's estimate of the human's torque (8.24) follows the coupling's in the hold phase
    hold = res.t > 15.0
    est, true = res.diag["tau_f_hat"][hold], res.diag["tau_op"][hold]
    assert np.abs(true).max() > 1e-4  # the human does push (2.8e-4 N m)
    assert np.abs(est - true).max() < 0.05 * np.abs(true).max()  # 1.7 % seen


def test_ch8_at_100_hz_with_the_thesis_kv_diverges_and_with_the_scenario_kv_holds():
    b, res = _run("ch8-teleop-redundant-100hz")
    assert metrics(res)["xE_final"] < 2e-4
    assert b.law.zoh_number(b.q0, 100.0) < 1.5
    bt = scenarios.build(scenarios.with_overrides(scenarios.load("ch8-teleop-redundant-100hz"), ["gains.Kv=[15, 10]"]))
    assert bt.law.zoh_number(bt.q0, 100.0) > 1.5  # beyond the warning threshold (the CLI's warning: below)
    with pytest.raises(SimulationError) as info:
        simulate_teleop(bt.teleop, bt.q0, duration=bt.duration)
    assert 9.0 < info.value.t < 11.0  # "about 10 s": 10.07 s seen
    kept = info.value.result.t
    assert len(kept) == int(info.value.t * 100) + 1 and kept[-1] <= info.value.t  # every sample before it is kept


def test_virtual_fixture_on_the_master():
    """A half-space on the master (a virtual fixture) stops an operator pushing into it."""
    pair = PairRobot(get_robot("omni_2d"), get_robot("omni_2d"))
    q0 = np.array([0.55, 0.43, 0.55, 0.43])
    x0 = pair.master.fk(q0[:2])
    fix = Environment(pair.master)
    fix.add("fixture", HalfSpace(stiffness=30.0, damping=0.5, point=x0 + np.array([0.0, -0.01]), normal=[0.0, 1.0]))
    setup = Teleop(pair, PassiveDecompositionLaw(pair), fixtures=fix,
                   coupling=VirtualCoupling(pair.master, x0 + np.array([0.0, -0.05]), 3.0, 0.3))
    res = simulate_teleop(setup, q0, duration=3.0)
    z = res.x[:, 1]
    assert z.min() > x0[1] - 0.01 - 0.01  # held near the surface, not 4 cm further at the target
    assert np.linalg.norm(res.diag["f_fix"][-1]) > 0.05
    assert res.diag["E_fix"][-1] < 0  # the fixture took energy out


def test_section_7_4_forces_are_the_thesis_sinusoids():
    t = 0.3
    f1 = SinusoidalForces.section_7_4_master()(t, None, None)
    f2 = SinusoidalForces.section_7_4_slave()(t, None, None)
    s, c = np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)
    assert np.allclose(f1, 1e-3 * np.array([s, c, s])) and np.allclose(f2, 1e-3 * np.array([c, s, c]))


def test_cli_warns_about_the_thesis_kv_at_100_hz(tmp_path):
    """teletune run warns on stderr (also with --json) when lambda_max(Mbar_E^-1 K_v) T > 1.5
    at the start, and prints the value; the scenario's own K_v gives no warning."""
    import subprocess
    import sys

    def run(*sets):
        args = [sys.executable, "-m", "teletune.cli", "run", "ch8-teleop-redundant-100hz", "--duration", "1",
                "--out", str(tmp_path), "--json", *[a for s in sets for a in ("--set", s)]]
        return subprocess.run(args, capture_output=True, text=True, timeout=300)

    p = run("gains.Kv=[15, 10]")
    assert p.returncode == 0, p.stderr
    assert "warning: lambda_max(Mbar_E^-1 K_v) T = " in p.stderr
    value = float(p.stderr.split("K_v) T = ")[1].split()[0])
    bt = scenarios.build(scenarios.with_overrides(scenarios.load("ch8-teleop-redundant-100hz"), ["gains.Kv=[15, 10]"]))
    assert value == pytest.approx(bt.law.zoh_number(bt.q0, 100.0), abs=0.005)  # printed to 3 digits
    assert value > 1.5
    quiet = run()
    assert quiet.returncode == 0 and "warning" not in quiet.stderr, quiet.stderr


def test_teleoperation_of_a_urdf_slave_runs_the_numpy_law_like_its_closed_form():
    """A URDF slave through pinocchio (``compiled = false``) has no compiled kernel: the law runs
    reference_compute, the reference given as one row like the kernel's; on its compiled chain
    (robots.serial) the kernel runs. Both coordinate like the closed-form RRR arm that the URDF
    models (their mass matrices differ by ~0.6 %), and like each other to rounding."""
    q0 = np.array([0.55, 0.43, 0.0, 1.57, 1.57])
    runs = {}
    for key, slave in (("pinocchio", get_robot("planar_rrr_urdf", compiled=False)), ("serial", get_robot("planar_rrr_urdf")),
                       ("closed", get_robot("planar_rrr"))):
        pair = PairRobot(get_robot("omni_2d"), slave)
        xm, xs = pair.master.fk(q0[:2]), pair.slave.fk(q0[2:])
        law = PassiveDecompositionLaw(pair, mapping=TaskMapping.coordinating(xm + np.array([0.01, 0.0]), xs))
        assert law.compiled == (key != "pinocchio")
        runs[key] = simulate_teleop(Teleop(pair, law), q0, duration=0.5).diag["xE_norm"]
    urdf, closed = runs["pinocchio"], runs["closed"]
    assert urdf[0] == pytest.approx(0.01, rel=1e-9) and urdf[-1] < 0.5 * urdf[0]  # coordinating
    assert np.abs(urdf - closed).max() < 1e-4 * urdf[0]  # 8e-6 seen
    assert np.abs(runs["serial"] - urdf).max() < 1e-9 * urdf[0]


def test_the_omni_teleoperates_a_panda_onto_a_table():
    """examples/scenarios/ch8-omni-panda.toml: the full 3-DOF Omni drives a 7-DOF Panda (four
    redundant DOF, the law's kernel on the Panda's compiled chain) in 3D through a rotated, scaled
    mapping, the force observer estimating the human's torque and a box table under the hand.
    The slave follows the mapped master to a fraction of a millimetre; the hand goes down 5 cm
    and stops on the table, less than 1 cm into its spring, which pushes back with K_s times that, and
    settles there (the human's coupling damped 10 N s/m); the table takes energy, never gives it; the
    null-space control lowers the joint-limit cost g; the observer's estimate is the modelled
    human's torque to a few percent after the first second."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch8-omni-panda.toml"
    sc = scenarios.load(str(path))
    b = scenarios.build(sc)
    pair = b.teleop.pair
    assert (pair.master.name, pair.slave.name, pair.slave.n, pair.slave.m) == ("omni", "panda", 7, 3)
    assert b.teleop.law.compiled  # the Panda's compiled chain (robots.serial)
    res = simulate_teleop(b.teleop, b.q0, duration=sc.duration)
    xE = np.linalg.norm(res.diag["xE"], axis=1)
    assert xE.max() < 1e-3, xE.max()
    xm, xs = res.x[:, :3], res.x[:, 3:]
    assert np.linalg.norm(xm[-1] - xm[0]) > 0.02  # the operator moved the stylus
    top = 0.437
    depth = top - xs[:, 2].min()
    assert xs[0, 2] - top > 0.045 and 0.0 < depth < 0.01 and abs(xs[-1, 2] - top) < 3e-3, (xs[0], depth, xs[-1])
    last = res.t > res.t[-1] - 1.0
    assert np.ptp(xs[last, 2]) < 1e-3, np.ptp(xs[last, 2])  # settled on the table (seen: 0.4 mm; 4.9 mm at 2 N s/m)
    f = np.linalg.norm(res.diag["f_env"], axis=1)
    assert f.max() > 1.0 and f[0] == 0.0, f.max()
    # the table's spring: the largest force is K_s times the deepest penetration, give or take
    # its damper (K_d = 5 N s/m) and the hand's sideways slide
    assert f.max() == pytest.approx(500.0 * depth, rel=0.3), (f.max(), depth)
    assert res.diag["E_env"].max() <= 1e-9, res.diag["E_env"].max()  # the energy the table put into the arm [J]
    g = res.diag["g"]
    assert g[-1] < 0.9 * g[0], (g[0], g[-1])
    late = res.t > 1.0
    op, est = res.diag["tau_op"][late], res.diag["tau_f_hat"][late]
    assert np.sqrt(((est - op) ** 2).mean()) < 0.05 * np.sqrt((op**2).mean())
