"""The experiment store against both databases it supports: a real SQLite file (WAL mode) and a
real PostgreSQL 15 server that the tests start themselves (conftest.postgres_url)."""

import datetime as dt
import itertools
import sqlite3

import pytest
import sqlalchemy as sa

from server.store import INTERRUPTED, Base, ExperimentRow, NotFound, Store, engine_for, utcnow

_dbs = itertools.count()


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'teletune.db'}"
    base = request.getfixturevalue("postgres_url")
    name = f"t{next(_dbs)}"
    with engine_for(base).execution_options(isolation_level="AUTOCOMMIT").connect() as c:
        c.execute(sa.text(f"create database {name}"))
    return base.rsplit("/", 1)[0] + f"/{name}"


def row(eid, status="created", scenario="ch3-emk", created=None, **kw):
    return ExperimentRow(id=eid, scenario_id=scenario, kind="arm", mode="simulate", device="sim", rate_hz=1000.0,
                         duration_s=2.0, status=status, progress=0.0, created_at=created or utcnow(),
                         request={"scenario": {"id": scenario}}, gains={"Kr": [1.0, 2.0, 3.0]}, metrics={}, loop={},
                         faults=[], recording_bytes=0, **kw)


def test_the_schema_is_migrated_to_the_models_with_nothing_left_over(url):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    store = Store(url)
    assert store.version == "0002"
    with store.engine.connect() as c:
        assert compare_metadata(MigrationContext.configure(c, opts={"compare_type": True}), Base.metadata) == []
    store.close()
    again = Store(url)  # opening an up-to-date database again changes nothing
    assert again.version == "0002"
    again.close()


def test_rows_round_trip_with_json_and_utc_times(url):
    store = Store(url)
    t = dt.datetime(2026, 12, 16, 6, 0, 0, 123456, tzinfo=dt.UTC)
    store.add(row("a" * 12, created=t))
    got = store.get("a" * 12)
    assert got.created_at == t and got.created_at.tzinfo is not None
    assert got.gains == {"Kr": [1.0, 2.0, 3.0]}
    store.update("a" * 12, status="running", metrics={"e_final": 1.5e-9}, progress=0.25)
    got = store.get("a" * 12)
    assert (got.status, got.metrics["e_final"], got.progress) == ("running", 1.5e-9, 0.25)
    with pytest.raises(AttributeError, match="no column 'bogus'"):
        store.update("a" * 12, bogus=1)
    with pytest.raises(NotFound, match=r"no experiment 'b+'; the store has 1"):
        store.get("b" * 12)
    store.delete("a" * 12)
    with pytest.raises(NotFound):
        store.get("a" * 12)
    with pytest.raises(sa.exc.StatementError, match="naive datetime"):
        store.add(row("c" * 12, created=dt.datetime(2026, 1, 1)))
    store.close()


def test_pages_and_filters(url):
    store = Store(url)
    t0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)
    for i in range(7):
        store.add(row(f"{i:012x}", status="finished" if i % 2 else "failed", scenario="ch3-emk" if i < 4 else "ch7-teleop",
                      created=t0 + dt.timedelta(hours=i)))
    rows, total = store.page(limit=3)
    assert total == 7 and [r.id for r in rows] == [f"{i:012x}" for i in (6, 5, 4)]  # newest first
    rows, total = store.page(limit=3, offset=6)
    assert total == 7 and [r.id for r in rows] == [f"{0:012x}"]
    rows, total = store.page(status=["finished"])
    assert total == 3 and {r.id for r in rows} == {f"{i:012x}" for i in (1, 3, 5)}
    rows, total = store.page(scenario="ch7-teleop", since=t0 + dt.timedelta(hours=5))
    assert total == 2 and {r.id for r in rows} == {f"{i:012x}" for i in (5, 6)}
    rows, total = store.page(until=t0 + dt.timedelta(hours=2))
    assert total == 2
    store.close()


def test_recover_marks_only_this_servers_running_experiments_failed(url):
    a, b = Store(url, owner="host:/data/a"), Store(url, owner="host:/data/b")
    a.add(row("000000000001", status="running"))
    a.add(row("000000000002", status="paused"))
    a.add(row("000000000003", status="finished"))
    b.add(row("000000000004", status="running"))
    assert sorted(a.recover()) == ["000000000001", "000000000002"]
    for eid in ("000000000001", "000000000002"):
        r = a.get(eid)
        assert (r.status, r.reason) == ("failed", INTERRUPTED) and r.ended_at is not None
    assert a.get("000000000003").status == "finished"
    assert b.get("000000000004").status == "running"  # another server's, on a shared database
    a.close()
    b.close()


def test_user_scenarios(url):
    store = Store(url)
    store.put_scenario("mine", "arm", {"id": "mine", "robot": "planar_rrr"})
    store.put_scenario("mine", "arm", {"id": "mine", "robot": "omni"})  # replaced
    assert store.get_scenario("mine") == {"id": "mine", "robot": "omni"}
    assert store.scenario_ids() == ["mine"] and store.get_scenario("other") is None
    assert store.delete_scenario("mine") and not store.delete_scenario("mine")
    store.close()


def test_sqlite_is_a_real_file_in_wal_mode(tmp_path):
    path = tmp_path / "teletune.db"
    store = Store(f"sqlite:///{path}")
    store.add(row("d" * 12))
    assert path.exists()
    with sqlite3.connect(path) as c:  # another connection, as another process would open it
        assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert c.execute("select status from experiments").fetchall() == [("created",)]
    store.close()


def test_a_bad_url_is_named():
    with pytest.raises(ValueError, match=r"'mysql://x': .*sqlite:///PATH or postgresql://"):
        engine_for("mysql://x")


def test_batch_runs_are_stored_once_each_and_interrupted_batches_are_found(url):
    from server.store import BatchRow

    store = Store(url, owner="me")
    store.add_batch(BatchRow(id="b1", name="kr", status="running", spec={"x": 1}, total=3, created_at=utcnow()))
    store.put_run("b1", 1, "finished", None, {"gains.Kr": 2.0}, {"e_final": 1e-9})
    store.put_run("b1", 0, "failed", "diverged", {"gains.Kr": 50.0}, {"e_final": None})
    store.put_run("b1", 1, "failed", "again", {"gains.Kr": 2.0}, {})  # a run already stored is kept
    assert store.run_counts("b1") == (2, 1)
    rows = [r.row() for r in store.runs("b1")]
    assert [(r["index"], r["status"], r["gains.Kr"], r["e_final"]) for r in rows] == [
        (0, "failed", 50.0, None), (1, "finished", 2.0, 1e-9)]
    assert store.interrupted_batches() == ["b1"]
    assert Store(url, owner="someone else").interrupted_batches() == []  # another server's batch is left alone
    store.update_batch("b1", status="finished")
    assert store.interrupted_batches() == [] and store.batch("b1").status == "finished"
    with pytest.raises(NotFound, match="no batch 'b2'"):
        store.batch("b2")
    store.close()
