"""Batches (scenarios.batch, server.batches, teletune batch): expansion, seeded samples, failed
runs recorded, bad specs refused, and each row the result of running its scenario alone."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.integrate

import scenarios
from scenarios import ScenarioError
from scenarios.batch import BatchSpec
from scenarios.run import run
from server.batches import run_batch, write_results
from server.realtime.offline import simulate_teleop

SHORT = {"duration": 0.3}


def test_a_grid_expands_to_every_combination_in_order():
    spec = BatchSpec(scenario="ch3-emk", sweep={"type": "grid", "params": {"gains.Kr": [1.0, 2.0, 3.0], "gains.alpha": [1.0, 4.0]}})
    runs = spec.runs()
    assert runs == [{"gains.Kr": a, "gains.alpha": b} for a in (1.0, 2.0, 3.0) for b in (1.0, 4.0)]


def test_random_samples_are_seeded_and_within_their_distributions():
    sweep = {"type": "random", "samples": 200, "seed": 3,
             "params": {"gains.Kr": {"dist": "log_uniform", "low": 0.1, "high": 10.0},
                        "gains.alpha": {"dist": "uniform", "low": 1.0, "high": 2.0},
                        "gains.ks": {"dist": "normal", "mean": 2.0, "std": 0.1}}}
    a = BatchSpec(scenario="ch3-emk-nullspace", sweep=sweep).runs()
    assert a == BatchSpec(scenario="ch3-emk-nullspace", sweep=sweep).runs()  # the same spec, the same runs
    b = BatchSpec(scenario="ch3-emk-nullspace", sweep=dict(sweep, seed=4)).runs()
    assert a != b
    kr = np.array([r["gains.Kr"] for r in a])
    assert kr.min() >= 0.1 and kr.max() <= 10.0
    assert np.mean(np.log10(kr)) == pytest.approx(0.0, abs=0.15)  # uniform in log10 over [-1, 1]: mean 0
    ks = np.array([r["gains.ks"] for r in a])
    assert ks.mean() == pytest.approx(2.0, abs=0.03) and ks.std() == pytest.approx(0.1, rel=0.2)


def test_bad_specs_are_refused_naming_the_run_path_and_value():
    with pytest.raises(ScenarioError, match=r"run 1 .*gains.Kr"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "list", "runs": [{"gains.Kr": 1.0}, {"gains.Kr": -5.0}]}).runs()
    with pytest.raises(ScenarioError, match="unknown key 'bogus'"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "list", "runs": [{"bogus": 1}]}).runs()
    with pytest.raises(ValueError, match="needs low <= high"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "random", "samples": 2, "params": {"gains.Kr": {"dist": "uniform", "low": 2, "high": 1}}})
    with pytest.raises(ValueError, match="finite"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "grid", "params": {"gains.Kr": [float("nan")]}})
    with pytest.raises(ScenarioError, match="the grid has 1000000 runs; allowed: at most 10000"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "grid", "params": {"gains.Kr": [1.0] * 1000, "gains.alpha": [1.0] * 1000}}).runs()
    with pytest.raises(ValueError, match="less than or equal to 10000"):
        BatchSpec(scenario="ch3-emk", sweep={"type": "random", "samples": 10001, "params": {"gains.Kr": {"dist": "normal", "mean": 1, "std": 0}}})


def test_every_row_is_its_scenario_run_alone_and_a_failed_run_is_recorded(tmp_path):
    """A list of four runs on two processes: three that converge and one whose K_r the 1 kHz
    sampled loop cannot hold (lambda_max(M^-1 K_r) T >> 2): it fails with its reason and the
    batch goes on. Each finished row's metrics equal those of its scenario run alone."""
    runs = [{**SHORT, "gains.Kr": 0.5}, {**SHORT, "gains.Kr": 0.8}, {**SHORT, "mode": "sampled", "rate": 1000.0, "gains.Kr": 50.0},
            {**SHORT, "gains.alpha": 4.0}]
    spec = BatchSpec(name="t", scenario="ch3-emk-nullspace", sweep={"type": "list", "runs": runs},
                     metrics=("e_final", "ys_final", "tau_max"))
    seen = []
    rows = run_batch(spec, workers=2, progress=lambda d, n: seen.append((d, n)))
    assert [r["index"] for r in rows] == [0, 1, 2, 3] and seen[-1] == (4, 4)
    assert [r["status"] for r in rows] == ["finished", "finished", "failed", "finished"]
    assert "not finite" in rows[2]["reason"]  # the loop's own words: "law torque is not finite"
    base = scenarios.load("ch3-emk-nullspace")
    for r in (rows[0], rows[1], rows[3]):
        alone = run(scenarios.with_overrides(base, runs[r["index"]])).summary
        assert r["reason"] is None
        for k in spec.metrics:
            assert r[k] == alone[k]  # the same computation, bit for bit
    files = write_results(rows, tmp_path)
    assert json.loads(files[0].read_text()) == rows
    assert files[1].read_text().count("\n") == 5  # header and four rows
    t = pq.read_table(files[2]).to_pylist()
    assert [x["status"] for x in t] == [r["status"] for r in rows] and t[1]["e_final"] == rows[1]["e_final"]


def test_the_command_line_runs_a_toml_batch_with_a_progress_bar(tmp_path):
    f = tmp_path / "sweep.toml"
    f.write_text('name = "kr"\nscenario = "ch3-emk"\nmetrics = ["e_final"]\n'
                 '[sweep]\ntype = "grid"\n[sweep.params]\n"gains.Kr" = [0.5, 1.0]\nduration = [0.2]\n')
    p = subprocess.run([sys.executable, "-m", "teletune.cli", "batch", str(f), "--workers", "2", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "2 runs, 0 failed" in p.stdout and "batch kr" in p.stderr and "2/2" in p.stderr  # the bar
    rows = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [r["gains.Kr"] for r in rows] == [0.5, 1.0] and all(r["e_final"] < 0.1 for r in rows)
    assert (tmp_path / "o" / "figures" / "e_final.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    f.write_text('scenario = "ch3-emk"\n[sweep]\ntype = "grid"\n[sweep.params]\n"gains.Kr" = [-1.0]\n')
    p = subprocess.run([sys.executable, "-m", "teletune.cli", "batch", str(f), "--out", str(tmp_path / "o2")],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 2 and "run 0" in p.stderr and "gains.Kr" in p.stderr and not (tmp_path / "o2").exists()


def _wait(client, bid, cond, timeout=240.0):
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        d = client.get(f"/api/batches/{bid}").json()
        if cond(d):
            return d
        time.sleep(0.2)
    raise AssertionError(f"batch {bid} never got there: {d}")


def test_batches_over_rest_results_in_every_format_and_errors(tmp_path):
    import io

    import pyarrow.csv as pacsv

    from tests.test_api import Server

    s = Server(tmp_path / "data", "--no-dashboard")
    try:
        c = s.client
        spec = {"name": "kr", "scenario": "ch3-emk", "metrics": ["e_final", "tau_max"],
                "sweep": {"type": "grid", "params": {"gains.Kr": [0.5, 1.0], "duration": [0.2, 0.4]}}}
        r = c.post("/api/batches", json=spec)
        assert r.status_code == 201, r.text
        bid = r.json()["id"]
        assert r.json()["total"] == 4
        d = _wait(c, bid, lambda d: d["status"] != "running")
        assert d["status"] == "finished" and d["done"] == 4 and d["failed"] == 0 and d["progress"] == 1.0
        rows = d["results"]
        assert [(x["gains.Kr"], x["duration"]) for x in rows] == [(0.5, 0.2), (0.5, 0.4), (1.0, 0.2), (1.0, 0.4)]
        alone = run(scenarios.with_overrides(scenarios.load("ch3-emk"), {"gains.Kr": 1.0, "duration": 0.4})).summary
        assert rows[3]["e_final"] == alone["e_final"]
        assert c.get(f"/api/batches/{bid}/results?format=json").json() == rows
        csv = pacsv.read_csv(io.BytesIO(c.get(f"/api/batches/{bid}/results?format=csv").content)).to_pylist()
        assert [x["e_final"] for x in csv] == pytest.approx([x["e_final"] for x in rows], rel=1e-12)
        pqt = pq.read_table(io.BytesIO(c.get(f"/api/batches/{bid}/results?format=parquet").content)).to_pylist()
        assert [x["index"] for x in pqt] == [0, 1, 2, 3]
        assert any(b["id"] == bid for b in c.get("/api/batches").json()["items"])
        assert list(d["figures"]) == ["e_final", "tau_max"]
        png = c.get(d["figures"]["e_final"])  # a heat map: the grid is over two parameters
        assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
        r = c.get(f"/api/batches/{bid}/figures/bogus.png")
        assert r.status_code == 404 and "e_final" in r.text
        # errors: a bad run, a bad format, an unknown batch, cancelling a finished one
        bad = dict(spec, sweep={"type": "list", "runs": [{"gains.Kr": 1.0}, {"gains.Kr": "fast"}]})
        r = c.post("/api/batches", json=bad)
        assert r.status_code == 422 and "run 1" in r.text and "Kr" in r.text, r.text
        assert c.get(f"/api/batches/{bid}/results?format=xls").status_code == 422
        assert c.get("/api/batches/nope").status_code == 404
        r = c.post(f"/api/batches/{bid}/cancel")
        assert r.status_code == 409 and "finished" in r.text
        assert c.get("/api/batches").json()["total"] == 1  # the refused batch was not stored
    finally:
        s.stop()


def test_an_interrupted_batch_resumes_after_a_restart_without_re_running_finished_runs(tmp_path):
    """The server is killed (SIGKILL) with a batch half done; the next server on the same data
    directory resumes it: every run once, the ones stored before the kill untouched."""
    import os
    import signal

    from tests.test_api import Server

    spec = {"name": "long", "scenario": "ch3-emk-nullspace", "metrics": ["e_final"],
            "sweep": {"type": "grid", "params": {"gains.Kr": [0.5 + 0.1 * i for i in range(10)], "duration": [60.0]}}}
    s = Server(tmp_path / "data", "--no-dashboard")
    try:
        bid = s.client.post("/api/batches", json=spec).json()["id"]
        before = _wait(s.client, bid, lambda d: d["done"] >= 2)
        assert before["status"] == "running" and before["done"] < 10
        os.killpg(s.proc.pid, signal.SIGKILL)
        s.proc.wait(10)
    finally:
        s.stop()
    kept = {r["index"]: r["finished_at"] for r in before["results"]}
    s2 = Server(tmp_path / "data", "--no-dashboard")
    try:
        d = _wait(s2.client, bid, lambda d: d["status"] != "running")
        assert d["status"] == "finished" and d["done"] == 10 and d["failed"] == 0
        assert [r["index"] for r in d["results"]] == list(range(10))
        for r in d["results"]:
            if r["index"] in kept:
                assert r["finished_at"] == kept[r["index"]]  # stored before the kill, not run again
    finally:
        s2.stop()


@pytest.mark.parametrize("kind", ["grid1", "grid2", "random", "list"])
def test_batch_figures_are_drawn_for_each_sweep_shape(tmp_path, kind):
    """One PNG per metric: against the parameter (one varied), a heat map (a grid over two), a
    histogram with scatters (random), against the run (a list); failed runs drawn apart."""
    from PIL import Image

    from server.store.figure import batch_pngs

    rng = np.random.default_rng(0)
    if kind == "grid2":
        rows = [{"a": a, "b": b, "status": "finished", "e": 10.0 ** -(a + b)} for a in (1, 2, 3) for b in (1, 2)]
        params = ["a", "b"]
    else:
        rows = [{"a": float(x), "status": "finished", "e": float(np.exp(-x))} for x in rng.uniform(0, 5, 30)]
        params = ["a"]
    rows[0].update(status="failed", e=None)
    paths = batch_pngs(rows, params, ["e", "status"], tmp_path, "t", "grid" if kind.startswith("grid") else kind)
    assert [p.name for p in paths] == ["e.png"]  # "status" is not a number: no figure
    img = np.asarray(Image.open(paths[0]).convert("L"), float)
    assert img.shape[0] > 250 and img.std() > 10  # drawn, not blank


# -- metric expressions, stop rules, plant sweeps, delay studies, Dask --------------------------
def test_metric_expressions_equal_numpy_on_the_recorded_signals():
    """Each expression equals the same NumPy computation on the run's own recording."""
    from scenarios.signals import metric, signals

    sc = scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), {"duration": 2.0})
    res = run(sc).result
    env = signals(res)
    t, e, tau = res.t, res.diag["e"], res.tau
    last = t > t[-1] - 0.5
    ne = np.linalg.norm(e, axis=1)
    nt = np.linalg.norm(tau, axis=1)
    cases = {
        "rms(norm(e)[t > t_end - 0.5])": np.sqrt(np.mean(ne[last] ** 2)),
        "max(abs(tau[:, 1]))": np.abs(tau[:, 1]).max(),
        "final(norm(diag.e))": ne[-1],
        "integral(norm(tau))": scipy.integrate.trapezoid(nt, t),
        "percentile(norm(e), 90)": np.percentile(ne, 90),
        "mean(q[:, 0]) - first(q)[0]": res.q[:, 0].mean() - res.q[0, 0],
        "sum((norm(e) > 1e-3) & (t > 0.1)) / 1000": np.sum((ne > 1e-3) & (t > 0.1)) / 1000,
    }
    for expr, want in cases.items():
        assert metric(expr, env) == pytest.approx(want, rel=1e-12, abs=1e-300), expr


def test_bad_expressions_and_stop_rules_are_refused_naming_the_field():
    from scenarios.signals import ExpressionError, metric

    grid = {"type": "grid", "params": {"gains.Kr": [1.0]}}
    with pytest.raises(ValueError, match=r"expressions.bad: .*'__import__' is not a function"):
        BatchSpec(scenario="ch3-emk", sweep=grid, expressions={"bad": "__import__('os')"})
    with pytest.raises(ValueError, match=r"expressions.bad: .*the only attributes are diag.NAME"):
        BatchSpec(scenario="ch3-emk", sweep=grid, expressions={"bad": "e.__class__"})
    with pytest.raises(ValueError, match=r"stop.0: .*not a formula"):
        BatchSpec(scenario="ch3-emk", sweep=grid, stop=["norm(e) >"])
    with pytest.raises(ValueError, match=r"only numbers are allowed"):
        BatchSpec(scenario="ch3-emk", sweep=grid, expressions={"s": "max('e')"})
    # names are checked against a short run of the base scenario, before anything runs
    with pytest.raises(ScenarioError, match=r"expressions.x: .*no signal 'xE' in this run; signals: .*e, .*q"):
        BatchSpec(scenario="ch3-emk", sweep=grid, expressions={"x": "max(norm(xE))"}).runs()
    with pytest.raises(ScenarioError, match=r"expressions.v: .*gives \d+ values.*reduce it"):
        BatchSpec(scenario="ch3-emk", sweep=grid, expressions={"v": "norm(e)"}).runs()
    with pytest.raises(ScenarioError, match=r"stop.0: .*one truth value per sample"):
        BatchSpec(scenario="ch3-emk", sweep=grid, stop=["max(norm(e)) > 1"]).runs()
    with pytest.raises(ExpressionError, match="no signal 'nope'"):
        metric("nope + 1", {"t": np.zeros(3)})


def test_stop_rules_cut_a_run_where_they_first_hold_and_plant_sweeps_keep_the_law_nominal():
    """A grid over the plant's p1 (the law keeps its nominal model) and K_r, with a stop rule
    |e| < 2 mm: every run converges from its 8 mm start, so each is cut at the first sample
    inside 2 mm, and its e_final is that sample's (just under 2 mm), its status ``stopped``.
    The plant's p1 changes the run (the cut time moves), K_r more so; and each row equals the
    same run cut by hand."""
    spec = BatchSpec(scenario="ch3-emk-nullspace",
                     sweep={"type": "grid", "params": {"plant.scale.p1": [0.8, 1.0, 1.2], "gains.Kr": [1.0, 3.0]}},
                     metrics=("e_final",), expressions={"t_stop": "t_end", "e_max": "max(norm(e))"},
                     stop=["(norm(e) < 2e-3) & (t > 0)"])
    rows = run_batch(spec, workers=2)
    assert [r["status"] for r in rows] == ["stopped"] * 6, rows
    for r in rows:
        assert "stop rule '(norm(e) < 2e-3) & (t > 0)' held at t = " in r["reason"]
        assert 1.5e-3 < r["e_final"] < 2e-3
        assert float(r["reason"].split("t = ")[1].split()[0]) == pytest.approx(r["t_stop"], abs=1e-9)
    t_stop = {(r["plant.scale.p1"], r["gains.Kr"]): r["t_stop"] for r in rows}
    assert t_stop[(0.8, 3.0)] != t_stop[(1.2, 3.0)]  # the plant moved the cut
    # the row of the heaviest plant is that run, cut by hand
    sc = scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), {"plant.scale.p1": 1.2, "gains.Kr": 3.0})
    res = run(sc).result
    ne = np.linalg.norm(res.diag["e"], axis=1)
    k = int(np.flatnonzero((ne < 2e-3) & (res.t > 0))[0])
    assert t_stop[(1.2, 3.0)] == pytest.approx(res.t[k], abs=1e-12)
    assert rows[5]["e_max"] == pytest.approx(ne[: k + 1].max(), rel=1e-12)


def test_a_delay_study_is_a_sweep_over_the_channel():
    """ch7-teleop over channel delays 0, 20 and 100 ms (1 s each): the coordination error grows
    with the delay (docs/teleoperation.md: about 1e-3 mm at 5 ms, 0.3 mm at 100 ms over the full run), and
    each row equals the delay's run alone."""
    base = {"duration": 1.0}
    short = scenarios.with_overrides(scenarios.load("ch7-teleop"), base).model_dump(mode="json")
    spec = BatchSpec(scenario=short, sweep={"type": "grid", "params": {"channel.delay": [0.0, 0.02, 0.1]}},
                     metrics=("xE_max",), expressions={"xE_rms_last": "rms(xE_norm[t > t_end - 0.5])"})
    rows = run_batch(spec, workers=2)
    assert [r["status"] for r in rows] == ["finished"] * 3, rows
    x = [r["xE_max"] for r in rows]
    assert x[0] < x[1] < x[2], x
    alone = run(scenarios.with_overrides(scenarios.load("ch7-teleop"), {**base, "channel.delay": 0.02})).summary
    assert rows[1]["xE_max"] == alone["xE_max"]


def test_a_teleoperation_plant_sweep_changes_the_slave_and_the_law_keeps_its_model():
    """ch7-teleop (1 s) over the simulated slave's mass parameter k1 (0.8, 1, 1.2 times the law's)
    with friction: the heavier slave lags further behind the master, so the coordination error
    differs between the rows, and each row equals that plant's run alone."""
    short = scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 1.0}).model_dump(mode="json")
    spec = BatchSpec(scenario=short, sweep={"type": "grid", "params": {"plant.slave.scale.k1": [0.8, 1.0, 1.2],
                                                                       "plant.slave.friction": [[0.01, 0.01, 0.01]]}},
                     metrics=("xE_max", "xE_rms"))
    rows = run_batch(spec, workers=2)
    assert [r["status"] for r in rows] == ["finished"] * 3, rows
    x = [r["xE_rms"] for r in rows]
    assert len(set(x)) == 3, x  # the plant changed each run
    # alone as the batch runs it: on the realtime worker's compiled loop (server.realtime.offline)
    nominal = run(scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 1.0}), teleop=simulate_teleop).summary
    assert nominal["xE_rms"] not in x  # with friction even k1 = 1 is not the law's model
    alone = run(scenarios.with_overrides(scenarios.load("ch7-teleop"), {"duration": 1.0, "plant.slave.scale.k1": 1.2,
                                                                        "plant.slave.friction": [0.01, 0.01, 0.01]}),
                teleop=simulate_teleop).summary
    assert alone["loop"] == "compiled"
    assert rows[2]["xE_rms"] == alone["xE_rms"] and rows[2]["xE_max"] == alone["xE_max"]


def test_the_dask_backend_gives_the_local_table(tmp_path):
    """A Dask LocalCluster on 127.0.0.1 (2 worker processes, no dashboards): the same batch
    (a random sample over a gain and the plant) gives the local backend's table, row for
    row and bit for bit; the command line runs it too (--backend dask --address)."""
    distributed = pytest.importorskip("distributed")
    short = scenarios.with_overrides(scenarios.load("ch3-emk"), SHORT).model_dump(mode="json")
    spec = BatchSpec(scenario=short, sweep={"type": "random", "samples": 6, "seed": 2,
                                            "params": {"gains.Kr": {"dist": "log_uniform", "low": 0.3, "high": 3.0},
                                                       "plant.scale.p1": {"dist": "uniform", "low": 0.8, "high": 1.2}}},
                     metrics=("e_final", "e_rms", "tau_max"), expressions={"e_last": "rms(norm(e)[t > t_end - 0.1])"})
    local = run_batch(spec, workers=2)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, worker_dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        done = []
        remote = run_batch(spec, backend="dask", address=addr, progress=lambda d, n: done.append(d))
        assert done[-1] == 6
        assert remote == local
        path = tmp_path / "b.json"
        path.write_text(spec.model_dump_json())
        p = subprocess.run([sys.executable, "-m", "teletune.cli", "batch", str(path), "--backend", "dask", "--address", addr,
                            "--out", str(tmp_path / "out"), "--json"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["backend"] == "dask"
    table = json.loads((tmp_path / "out" / "results.json").read_text())
    assert table == local
    bad = subprocess.run([sys.executable, "-m", "teletune.cli", "batch", str(path), "--backend", "dask"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--backend dask needs --address" in bad.stderr


def test_streamed_rows_are_not_kept_and_equal_the_kept_ones():
    """keep=False (the server's way: rows go to the store as they finish): nothing is kept in
    the parent, every row reaches on_row once, and the rows equal a kept run's (12 runs, more
    than the submission window of 2 processes)."""
    short = scenarios.with_overrides(scenarios.load("ch3-emk"), {"duration": 0.05}).model_dump(mode="json")
    spec = BatchSpec(scenario=short, sweep={"type": "grid", "params": {"gains.Kr": [0.5 + 0.1 * i for i in range(12)]}},
                     metrics=("e_final",))
    seen = []
    assert run_batch(spec, workers=2, on_row=seen.append, keep=False) == []
    kept = run_batch(spec, workers=2)
    assert sorted(seen, key=lambda r: r["index"]) == kept and len(kept) == 12


def test_a_realtime_batch_runs_each_run_through_the_worker(tmp_path):
    """mode = realtime: each run goes through the realtime worker on the simulated device, one
    at a time. A stop rule (t > 0.25 s) stops each run in the loop (status stopped, the
    metrics those of the rows up to the stop); the error there is the offline sampled run's at
    the same time (saturated like the worker's) within 20 % (2-7 % seen; what differs: the worker's torque
    rate limit over the first 20 ms and the host's missed deadlines; without them the two are
    one computation, tests/test_lockstep.py); the loop's statistics are metrics too; names the
    telemetry does not have are refused before anything runs."""
    from server.batches import probe_realtime

    short = scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), {"duration": 2.0}).model_dump(mode="json")
    spec = BatchSpec(scenario=short, mode="realtime", sweep={"type": "list", "runs": [{"gains.Kr": 1.0}, {"gains.Kr": 3.0}]},
                     metrics=("e_final", "sim_time_s", "loop.missed_ticks"),
                     expressions={"e_at_stop": "final(norm(e))", "xd0": "first(xd)[0]"}, stop=["t > 0.25"])
    probe_realtime(spec)
    with pytest.raises(ScenarioError, match=r"expressions.r: .*no signal 'ref'.*xd"):
        probe_realtime(BatchSpec.model_validate(spec.model_dump() | {"expressions": {"r": "max(ref)"}}))
    rows = run_batch(spec)
    assert [r["status"] for r in rows] == ["stopped", "stopped"], rows
    for r, kr in zip(rows, (1.0, 3.0), strict=True):
        m = re.fullmatch(r"stop rule 't > 0.25' held at t = (\S+) s", r["reason"])
        assert m, r["reason"]
        # the first recorded tick past 0.25 s: the next one, unless the host made the loop miss
        # deadlines there (seen: 0.254 s on a loaded host); the run's missed total bounds that
        held = float(m.group(1))
        assert 0.25 < held <= 0.25 + 1e-3 * (1 + r["loop.missed_ticks"]) + 1e-9, (held, r["loop.missed_ticks"])
        assert r["sim_time_s"] == pytest.approx(held, abs=1e-9)  # the metrics are those at the cut
        assert r["e_at_stop"] == pytest.approx(r["e_final"], rel=1e-12)
        assert isinstance(r["loop.missed_ticks"], int)
        off = run(scenarios.with_overrides(scenarios.parse(short), {
            "gains.Kr": kr, "mode": "sampled", "rate": 1000.0, "options.saturate": True,
            "duration": round(r["sim_time_s"], 3)})).summary
        print(f"Kr = {kr}: e at the stop {r['e_final']:.4e} m realtime, {off['e_final']:.4e} m offline; "
              f"missed {r['loop.missed_ticks']}")
        assert r["e_final"] == pytest.approx(off["e_final"], rel=0.2)  # 2-7 % seen


def test_a_realtime_batch_over_rest_waits_for_the_device_and_the_estop_stops_it(tmp_path):
    """Over REST a realtime batch takes its turn on the simulator: submitted while a realtime
    experiment runs, its first run starts only after that experiment has ended. The e-stop
    stops a batch's run too; that run is recorded failed, saying so, and the batch goes on."""
    import datetime as dt
    import glob
    import tempfile
    import time

    from tests.test_api import Server, wait_status

    s = Server(tmp_path / "data", "--no-dashboard")
    try:
        c = s.client
        r = c.post("/api/experiments", json={"scenario": "ch3-emk", "mode": "realtime", "duration_s": 2.0})
        eid = r.json()["id"]
        assert c.post(f"/api/experiments/{eid}/start").status_code == 200
        spec = {"name": "rt", "scenario": "ch3-emk", "mode": "realtime", "metrics": ["e_final", "sim_time_s"],
                "sweep": {"type": "list", "runs": [{"duration": 0.3}, {"duration": 20.0}, {"duration": 0.3}]}}
        before = set(glob.glob(os.path.join(tempfile.gettempdir(), "teletune-batch-rt-*")))
        r = c.post("/api/batches", json=spec)
        assert r.status_code == 201, r.text
        bid = r.json()["id"]
        exp = wait_status(c, eid)
        assert exp["status"] == "finished"
        d = _wait(c, bid, lambda d: d["done"] >= 1, timeout=60)
        first = d["results"][0]
        # its duration (0.3 s, not the next run's 20 s): the last recorded tick is 299 at 1 kHz,
        # earlier by a tick for each deadline a loaded host made it miss at the very end (0.297,
        # two missed, in a loaded clean-clone run); 20 in a row would be a stall
        assert first["status"] == "finished" and 0.299 - 0.020 <= first["sim_time_s"] <= 0.299 + 1e-9, first
        assert dt.datetime.fromisoformat(first["finished_at"]) > dt.datetime.fromisoformat(exp["ended_at"])
        # the 20 s run is under way: its recorder's raw file (in the run's own temporary folder)
        # holds 3000 rows of at least the loop's 11 columns (more than the 0.3 s runs ever do)
        pattern = os.path.join(tempfile.gettempdir(), "teletune-batch-rt-*")
        ours = set(glob.glob(pattern)) - before  # not another run's folder (of another suite on this host)

        def second_run_going():
            ours.update(set(glob.glob(pattern)) - before)
            for f in (os.path.join(p, "telemetry.f64") for p in ours):
                try:
                    if os.path.getsize(f) >= 3000 * 11 * 8:
                        return True
                except OSError:
                    pass
            return False

        deadline = time.monotonic() + 60
        while not second_run_going():
            assert time.monotonic() < deadline, "the batch's 20 s run did not get under way in 60 s"
            time.sleep(0.05)
        assert c.post("/api/estop").status_code == 200
        d = _wait(c, bid, lambda d: d["status"] != "running", timeout=60)
        res = d["results"]
        assert [x["status"] for x in res] == ["finished", "failed", "finished"], res
        assert "before its end" in res[1]["reason"] and res[1]["sim_time_s"] < 19.0
        assert d["status"] == "finished" and d["failed"] == 1
        # every run's temporary folder went with it, the e-stopped one's too
        assert ours and not [p for p in ours if os.path.exists(p)]
    finally:
        s.stop()


def test_a_plant_sweep_on_a_urdf_arm_scales_its_bodies_and_the_law_keeps_its_model():
    """examples/scenarios/ch4-panda-position.toml (0.5 s) over the Panda's hand link: its mass
    and first moments (m, m c) together scaled 1.0 and 1.5 times the URDF's (the centre of mass
    stays, the link is heavier), the law on the nominal model. The plant's M and G are those
    of the changed inertias (pinocchio, linear in phi), the heavier hand leaves a larger error,
    and each row equals that plant's run alone."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "scenarios" / "ch4-panda-position.toml"
    base = scenarios.with_overrides(scenarios.load(str(path)), {"duration": 0.5})
    link = "panda_joint7"
    params = {f"plant.scale.{w}_{link}": [1.0, 1.5] for w in ("m", "mcx", "mcy", "mcz")}
    runs = [{k: v[i] for k, v in params.items()} for i in range(2)]
    spec = BatchSpec(scenario=base.model_dump(mode="json"), sweep={"type": "list", "runs": runs},
                     metrics=("e_max", "e_rms"))
    rows = run_batch(spec, workers=2)
    assert [r["status"] for r in rows] == ["finished"] * 2, rows
    assert rows[1]["e_rms"] > 1.05 * rows[0]["e_rms"], rows
    heavy = scenarios.with_overrides(base, {k: v[1] for k, v in params.items()})
    b = scenarios.build(heavy)
    assert b.plant is not b.robot and b.law.robot is b.robot  # the law keeps the nominal Panda
    i = b.robot.phi_dyn_names.index(f"m_{link}")
    assert b.plant.phi_dyn[i] == pytest.approx(1.5 * b.robot.phi_dyn[i], rel=1e-15)
    q = b.robot.home
    dphi = b.plant.phi_dyn - b.robot.phi_dyn
    np.testing.assert_allclose(b.plant.gravity(q) - b.robot.gravity(q),
                               b.robot.regressor(q, np.zeros(7), np.zeros(7), np.zeros(7))[:, : len(dphi)] @ dphi,
                               atol=1e-10)  # G is linear in phi: the change is the regressor's
    alone = run(heavy).summary
    assert rows[1]["e_rms"] == alone["e_rms"] and rows[1]["e_max"] == alone["e_max"]
