"""The scenario models (scenarios/), the law and sub-task registry (controllers.LAWS), the wall
models and the experiment spec: validation, errors that name the path, JSON round trips."""

import json

import numpy as np
import pydantic
import pytest

import scenarios
from controllers import LAWS, SUBTASK_SPECS, SUBTASKS, GainError, Law, UnknownLawError, get_law
from robots import JointLimitError, get_robot
from scenarios import ArmScenario, ArmSetup, ScenarioError, TeleopScenario, TeleopSetup
from sim.environment import BoxModel, HalfSpace, WallError, wall_from

ALL = scenarios.available()


def test_the_built_in_scenarios_are_the_thesis_studies():
    assert ALL == sorted([
        "ch3-adaptive", "ch3-adaptive-nullspace", "ch3-emk", "ch3-emk-nullspace", "ch4-extended-adaptive",
        "ch4-extended-adaptive-1khz", "ch5-robust", "ch6-ofb", "ch6-ofb-gravity", "ch7-teleop", "ch7-teleop-offset", "ch8-teleop-redundant",
        "ch8-teleop-redundant-100hz",
    ])


@pytest.mark.parametrize("sid", ALL)
def test_every_built_in_scenario_loads_builds_and_survives_a_json_round_trip(sid):
    sc = scenarios.load(sid)
    assert sc.id == sid and isinstance(sc, TeleopScenario if sid.startswith(("ch7", "ch8")) else ArmScenario)
    assert type(sc).model_validate_json(sc.model_dump_json()) == sc
    assert scenarios.parse(json.loads(sc.model_dump_json())) == sc  # the union picks the kind back
    built = scenarios.build(sc)
    assert isinstance(built, TeleopSetup if sc.kind == "teleop" else ArmSetup)
    assert built.law.name == sc.law.type
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        sc.duration = 1.0  # type: ignore[misc]


def test_an_arm_setup_is_typed_and_frozen():
    b = scenarios.build(scenarios.load("ch3-emk-nullspace"))
    kw = b.sim_kwargs()
    assert kw["duration"] == 60.0 and kw["dt"] == 1e-3 and kw["mode"] == "continuous" and kw["reference"] is b.trajectory
    assert np.array_equal(b.q0, [0.0, 1.5, 1.5]) and b.law.gains["Kr"].tolist() == [3.0] * 3
    with pytest.raises(AttributeError):
        b.law = None  # type: ignore[misc]


@pytest.mark.parametrize("sets,match", [
    (["gainz.Kr=1"], "unknown key 'gainz'; valid keys: kind, id"),
    (["law.adaptivee=true"], "unknown key 'law.adaptivee'"),
    (["law.null_space=3.18"], "law.null_space = 3.18; allowed: '3.15', '3.17' or 'none'"),
    (["law.type=ch9"], "law.type = 'ch9'; allowed: 'ch3-null-space'"),
    (["duration=-1"], "duration = -1; allowed: greater than 0"),
    (["duration=inf"], "duration = inf; allowed: a finite number"),
    (["gains.Kr=nan"], "gains.Kr = nan; allowed: a finite number"),
    (["subtasks.0.joint=7"], "JointTarget.joint = 7: allowed joint indices 0..2"),
    (["trajectory.equation=\"9.9\""], "trajectory.equation = '9.9'; allowed: '3.40', '4.27', '5.39' or '6.11'"),
    (["kind=\"x\""], "kind = 'x'; allowed: 'arm', 'teleop'"),
])
def test_bad_overrides_name_the_path_the_value_and_what_is_allowed(sets, match):
    sc = scenarios.load("ch3-emk-nullspace")
    with pytest.raises(ScenarioError) as err:
        scenarios.with_overrides(sc, sets)
    assert match in str(err.value)
    assert scenarios.load("ch3-emk-nullspace") == sc  # nothing changed


def test_errors_from_the_robots_and_the_gain_schema_name_them_too():
    sc = scenarios.load("ch3-emk-nullspace")
    with pytest.raises(GainError, match="'Kq'") as err:
        scenarios.with_overrides(sc, {"gains.Kq": 3.0})
    assert "Kr[3]: [0, 1000]" in str(err.value)
    with pytest.raises(GainError, match="Kr"):
        scenarios.with_overrides(sc, {"gains.Kr": [1.0, 2.0]})  # 3 joints
    with pytest.raises(JointLimitError, match="theta2"):
        scenarios.with_overrides(sc, {"q0": [0.0, 9.0, 0.0]})
    t = scenarios.load("ch8-teleop-redundant")
    for sets, match in ((["channel.loss=1.0"], "channel.loss = 1.0; allowed: less than 1"),
                        (["walls.0.stiffness=-2"], "walls.0.stiffness = -2; allowed: greater than or equal to 0"),
                        (["walls.0.type=\"sphere\""], "walls.0.type = 'sphere'; allowed: 'box', 'half_space'"),
                        (["operator.type=\"x\""], "operator.type = 'x'; allowed: 'sines', 'coupling', 'recorded'")):
        with pytest.raises(ScenarioError, match=match.replace(".", r"\.").replace("(", r"\(")):
            scenarios.with_overrides(t, sets)


def test_overrides_as_a_dict_or_as_set_strings_give_the_same_scenario():
    sc = scenarios.load("ch8-teleop-redundant")
    a = scenarios.with_overrides(sc, {"gains.Kv": [12.0, 8.0], "walls.0.stiffness": 0.2, "channel.delay": 0.01})
    b = sc.with_overrides(["gains.Kv=[12, 8]", "walls.0.stiffness=0.2", "channel.delay=0.01"])  # the method
    assert a == b and a != sc
    assert isinstance(a.build(), TeleopSetup)
    assert a.gains["Kv"] == (12.0, 8.0) and a.walls[0].stiffness == 0.2
    built = scenarios.build(a)
    assert built.teleop.to_slave.delay == 0.01 and built.teleop.environment.walls["surface"].stiffness == 0.2


def test_a_users_scenario_file_resolves_its_csv_relative_to_itself(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "path.csv").write_text("t,x,y\n0,0.01,0.14\n1,0.02,0.15\n2,0.03,0.15\n3,0.03,0.16\n")
    f = tmp_path / "mine.toml"
    f.write_text('robot = "planar_rrr"\nq0 = [0.0, 1.5, 1.5]\n[law]\ntype = "ch3-null-space"\nnull_space = "none"\n'
                 '[trajectory]\ntype = "csv"\npath = "data/path.csv"\n')
    sc = scenarios.load(str(f))
    assert sc.id == "mine" and sc.trajectory.path == str((tmp_path / "data" / "path.csv").resolve())
    assert scenarios.build(sc).trajectory(1.0)[0] == pytest.approx([0.02, 0.15])
    f.write_text('robot = "planar_rrr"\nbogus = 1\n[law]\ntype = "ch3-null-space"\n[trajectory]\ntype = "thesis"\nequation = "3.40"\n')
    with pytest.raises(ScenarioError, match="unknown key 'bogus'"):
        scenarios.load(str(f))
    with pytest.raises(ScenarioError, match="unknown scenario 'ch9'; built-in scenarios: ch3-adaptive"):
        scenarios.load("ch9")


def test_the_registry_holds_every_law_with_its_options_model():
    assert set(LAWS) == {"ch3-null-space", "ch4-extended-jacobian", "ch5-robust", "ch6-output-feedback",
                         "ch7-passive-decomposition", "joint-pd", "zero"}
    assert set(SUBTASKS) == set(SUBTASK_SPECS) == {"joint_target", "laser_tracer", "joint_equalisation", "joint_limits",
                                                   "manipulability", "elbow"}
    rrr = get_robot("planar_rrr")
    for name, cls in LAWS.items():
        assert issubclass(cls, Law) and cls.name == name and cls.summary
        d = cls.describe(None)
        assert d["name"] == name and d["options"]["additionalProperties"] is False
        with pytest.raises(pydantic.ValidationError):
            cls.Options(bogus=1)
    law = get_law("ch3-null-space").from_options(rrr, {"Kr": 2.0}, LAWS["ch3-null-space"].Options(adaptive=True),
                                                 [SUBTASK_SPECS["joint_target"](joint=0, target=0.5).build()])
    assert law.adaptive and law.gains["Kr"].tolist() == [2.0] * 3
    gains = LAWS["ch3-null-space"].describe(rrr)["gains"]
    assert [g["name"] for g in gains] == ["alpha", "Kr", "ks", "Gamma", "eps"] and gains[1]["size"] == 3
    with pytest.raises(ValueError, match="takes 0 to 1 sub-tasks, got 2"):
        get_law("ch3-null-space").from_options(rrr, {}, None, [SUBTASKS["joint_target"](0, 0.5)] * 2)
    with pytest.raises(UnknownLawError, match="unknown law 'ch9'; laws: ch3-null-space"):
        get_law("ch9")
    with pytest.raises(pydantic.ValidationError, match="finite"):
        SUBTASK_SPECS["joint_target"](joint=0, target=float("nan"))


def test_walls_are_parsed_in_one_place():
    box = wall_from({"type": "box", "corner": [0.0, -0.2], "size": [0.4, -0.4], "stiffness": 0.1})
    assert np.allclose(box.center, [0.2, -0.4]) and np.allclose(box.half, [0.2, 0.2])
    assert isinstance(wall_from({"type": "half_space", "point": [0, 0], "normal": [0, 2]}), HalfSpace)
    assert BoxModel(center=(0.0, 0.0), half=(1.0, 1.0)).type == "box"  # the default type
    for bad, match in (({"type": "sphere"}, "wall type = 'sphere'; allowed: box, half_space"),
                       ({"type": "half_space", "point": [0, 0], "normal": [0, 1], "stiffness": -1}, "stiffness"),
                       ({"type": "box", "center": [0, float("nan")], "half": [1, 1]}, "finite"),
                       ({"type": "box", "center": [0, 0], "half": [0, 1]}, "half extents must be > 0"),
                       ({"type": "half_space", "point": [0, 0], "normal": [0, 0]}, "non-zero"),
                       ({"center": [0, 0], "half": [1, 1], "bogus": 1}, "bogus")):
        with pytest.raises(WallError, match=match):
            wall_from(bad)


def test_the_experiment_spec_carries_the_scenario_model_and_takes_no_file_or_server_settings(tmp_path):
    from server.realtime.spec import ExperimentSpec

    spec = ExperimentSpec(scenario="ch3-emk-nullspace", overrides={"gains.Kr": 0.8}, duration=1.0)
    assert isinstance(spec.scenario, ArmScenario) and spec.scenario.gains["Kr"] == 0.8
    again = ExperimentSpec.model_validate_json(spec.model_dump_json())
    assert again == spec  # what the worker gets is what the parent validated
    f = tmp_path / "mine.toml"
    f.write_text(scenarios.load("ch3-emk").model_dump_json())
    with pytest.raises(pydantic.ValidationError, match="not a built-in scenario id"):
        ExperimentSpec(scenario=str(f))
    for server_side in ({"law_wrapper": "os:system"}, {"libhd": "/tmp/x.so"}):
        with pytest.raises(pydantic.ValidationError, match="Extra inputs"):
            ExperimentSpec(scenario="ch3-emk", **server_side)
    with pytest.raises(pydantic.ValidationError, match="rate"):
        ExperimentSpec(scenario="ch3-emk", rate=float("nan"))


def test_the_robot_size_table_matches_the_robots():
    """scenarios.robot_sizes answers a bad gain before the robots load: its sizes are theirs."""
    from robots import get_robot
    from scenarios.robot_sizes import known, sizes

    for name in known():
        r, s = get_robot(name), sizes(name)
        assert (s.n, s.m, s.p, len(s.kin_names)) == (r.n, r.m, r.p, len(r.kin_names)), name
    assert sizes("planar_nlink", {"n": 7}) is None and sizes("urdf:arm.urdf") is None


@pytest.mark.parametrize("sid", [s for s in scenarios.available() if scenarios.load(s).kind == "arm"])
def test_a_bad_gain_is_answered_before_the_build_with_the_builds_error(sid):
    """Out of range, a wrong-sized list and an unknown name: the early check's GainError is
    the one the law raises when built with the robot, word for word (that nothing loads on
    the way: tests/test_cli.py)."""
    from scenarios.setups import build

    sc = scenarios.load(sid)
    schema = build(sc).law.schema
    spec = schema.specs[0]
    wrong_size = [spec.lo] * (schema.sizes[spec.name] + 1)
    for value in (spec.hi * 2.0 + 1.0, spec.lo - 1.0, wrong_size):
        bad = scenarios.parse({**sc.model_dump(mode="json"), "gains": {**sc.gains, spec.name: value}})
        with pytest.raises(GainError) as built:
            build(bad)
        with pytest.raises(GainError) as early:
            scenarios.with_overrides(sc, {f"gains.{spec.name}": value})
        assert str(early.value) == str(built.value)
    with pytest.raises(scenarios.ScenarioError) as err:
        scenarios.with_overrides(sc, {"gainz.x": 1.0})
    assert schema.listing() in str(err.value)


def test_a_spatial_mapping_rotation_is_a_rotation_matrix_for_a_spatial_task():
    """mapping.rotation (x_s = offset + scale R x_m for m = 3 tasks): a rotation builds into
    the law's mapping; a matrix that is not a rotation (a reflection, a shear), a rotation for
    a planar task and both rotation forms at once are refused, naming the field and what is
    allowed."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch8-omni-panda.toml"
    sc = scenarios.load(str(path))
    b = scenarios.build(sc)
    R = np.array(sc.mapping.rotation)
    np.testing.assert_allclose(b.teleop.law._Amap, 2.0 * R, atol=0)
    bad = {"reflection": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],
           "shear": [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}
    for m in bad.values():
        with pytest.raises(scenarios.ScenarioError, match=r"mapping.rotation = .*allowed: a rotation matrix"):
            scenarios.build(scenarios.with_overrides(sc, {"mapping.rotation": m}))
    with pytest.raises(scenarios.ScenarioError, match="not both"):
        scenarios.build(scenarios.with_overrides(sc, {"mapping.rotation_deg": 10.0}))
    with pytest.raises(scenarios.ScenarioError, match=r"mapping.rotation is for spatial \(m = 3\) tasks.*m = 2"):
        scenarios.build(scenarios.with_overrides(scenarios.load("ch8-teleop-redundant"), {"mapping.rotation": bad["shear"]}))


def test_a_joint_space_law_follows_a_path_of_the_joints_on_a_redundant_arm():
    """Joint PD on the planar RRR arm (n = 3 joints, m = 2 task coordinates): its trajectory has
    one coordinate per joint (a 3-column path builds and is followed; a 2-column one is refused
    naming n), where the task-space laws' has one per task coordinate."""
    from sim import simulate

    body = {"id": "pd-rrr", "robot": "planar_rrr", "q0": [0.1, 1.2, 1.0], "duration": 2.0,
            "law": {"type": "joint-pd"}, "gains": {"Kp": 20.0, "Kd": 3.0},
            "trajectory": {"type": "sines", "constants": [0.1, 1.2, 1.0], "terms": [[0, 0.1, 0.5, 0.0, 0.0]]}}
    b = scenarios.build(scenarios.parse(body))
    assert b.law.ref_space == "joint" and (b.robot.n, b.robot.m) == (3, 2)
    res = simulate(b.plant, b.law, b.q0, b.qd0, **b.sim_kwargs())
    ref = b.sim_kwargs()["reference"]
    assert np.abs(res.q[-1] - ref(res.t[-1])[0]).max() < 0.02  # PD with gravity: a small lag
    two = {**body, "trajectory": {"type": "sines", "constants": [0.1, 1.2], "terms": [[0, 0.1, 0.5, 0.0, 0.0]]}}
    with pytest.raises(ScenarioError, match=r"n = 3 joints"):
        scenarios.build(scenarios.parse(two))
