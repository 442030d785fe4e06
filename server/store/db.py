"""The experiment store: metadata and metrics in a relational database (SQLAlchemy 2).

One :class:`Store` per server. The URL picks the database:

* ``sqlite:///PATH`` (the embedded default: ``teletune.db`` in the data directory), opened in
  WAL mode with a busy timeout, so the API's readers never wait for the writer;
* ``postgresql://user@host:port/db`` (psycopg 3) for a lab's shared server.

The schema is versioned with Alembic (``server/store/migrations``); :class:`Store` upgrades the
database to the newest version when it opens it, so an old file keeps working.

Tables: ``experiments`` (one row per experiment: what was asked, its status and reason, its
progress, the gains in force, the metrics and loop statistics, the faults, the recording's
file and size), ``scenarios`` (the users' scenarios, as validated models), ``batches`` (one
per batch: its spec, status and size) and ``batch_runs`` (each finished run of a batch, stored
as it finishes: its parameters, status, reason and metrics).

Every server has an ``owner`` tag (its host and data directory). On open,
:meth:`Store.recover` marks that owner's experiments left ``running`` or ``paused`` by a
server that died as ``failed`` with the reason "server stopped while running"; another
server's experiments on a shared database are left alone.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from importlib import resources
from typing import Any

import sqlalchemy as sa
from sqlalchemy import JSON, DateTime, Float, Integer, String, Text, event
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

#: every status an experiment can have; the life cycle is created -> running (<-> paused) ->
#: finished | stopped | failed
STATUSES = ("created", "running", "paused", "finished", "stopped", "failed")
ACTIVE = ("running", "paused")
FINAL = ("finished", "stopped", "failed")
INTERRUPTED = "server stopped while running"


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    pass


class UTCDateTime(sa.TypeDecorator[dt.datetime]):
    """Timezone-aware UTC on both databases (SQLite stores naive text)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to the store; use UTC")
        return value.astimezone(dt.UTC)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value.astimezone(dt.UTC)


class ExperimentRow(Base):
    __tablename__ = "experiments"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    owner: Mapped[str] = mapped_column(String(512), index=True)
    scenario_id: Mapped[str] = mapped_column(String(128), index=True)
    kind: Mapped[str] = mapped_column(String(16))
    mode: Mapped[str] = mapped_column(String(16))
    device: Mapped[str] = mapped_column(String(16))
    rate_hz: Mapped[float] = mapped_column(Float)
    duration_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, index=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    ended_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    #: the request as validated: the full scenario model (overrides applied) and the options
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    gains: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    loop: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    faults: Mapped[list[Any]] = mapped_column(JSON, default=list)
    recording: Mapped[str | None] = mapped_column(Text, nullable=True)
    recording_bytes: Mapped[int] = mapped_column(Integer, default=0)
    recording_error: Mapped[str | None] = mapped_column(Text, nullable=True)

    def to_dict(self) -> dict[str, Any]:
        out = {c.name: getattr(self, c.name) for c in self.__table__.columns}
        for k in ("created_at", "started_at", "ended_at"):
            out[k] = out[k].isoformat() if out[k] is not None else None
        return out


class ScenarioRow(Base):
    __tablename__ = "scenarios"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))
    body: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)


class BatchRow(Base):
    __tablename__ = "batches"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    owner: Mapped[str] = mapped_column(String(512), index=True)
    name: Mapped[str] = mapped_column(String(64))
    #: created -> running -> finished | cancelled | failed (running also while interrupted:
    #: the next server of the same owner resumes it)
    status: Mapped[str] = mapped_column(String(16), index=True)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    spec: Mapped[dict[str, Any]] = mapped_column(JSON)
    total: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, index=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)
    ended_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)

    def to_dict(self) -> dict[str, Any]:
        out = {c.name: getattr(self, c.name) for c in self.__table__.columns}
        for k in ("created_at", "started_at", "ended_at"):
            out[k] = out[k].isoformat() if out[k] is not None else None
        return out


class BatchRunRow(Base):
    __tablename__ = "batch_runs"

    batch_id: Mapped[str] = mapped_column(String(32), sa.ForeignKey("batches.id", ondelete="CASCADE"), primary_key=True)
    index: Mapped[int] = mapped_column(Integer, primary_key=True)
    status: Mapped[str] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON)
    finished_at: Mapped[dt.datetime] = mapped_column(UTCDateTime)

    def row(self) -> dict[str, Any]:
        """The results-table row: index, parameters, status, reason, metrics, finished_at."""
        return {"index": self.index, **self.params, "status": self.status, "reason": self.reason, **self.metrics,
                "finished_at": self.finished_at.isoformat()}


class NotFound(KeyError):
    """No such row; the message lists what exists (or how many)."""

    def __str__(self) -> str:
        return str(self.args[0])


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=10000")
    cur.close()


def engine_for(url: str) -> sa.Engine:
    """An engine for ``url``: SQLite in WAL mode, or PostgreSQL through psycopg 3."""
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url[len("postgresql://"):]
    if url.startswith("sqlite"):
        engine = sa.create_engine(url, connect_args={"check_same_thread": False, "timeout": 10})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    if url.startswith("postgresql+psycopg://"):
        return sa.create_engine(url, pool_pre_ping=True)
    raise ValueError(f"--db {url!r}: not a database URL this server takes; use sqlite:///PATH or "
                     "postgresql://user@host:port/dbname")


def migrate(engine: sa.Engine) -> str:
    """Upgrade the database to the newest schema version (Alembic); returns that version."""
    from alembic import command
    from alembic.config import Config
    from alembic.runtime.migration import MigrationContext

    cfg = Config()
    cfg.set_main_option("script_location", str(resources.files("server.store") / "migrations"))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
    with engine.connect() as conn:
        return str(MigrationContext.configure(conn).get_current_revision())


class Store:
    """The experiments and user scenarios of one server (see the module docstring)."""

    def __init__(self, url: str, owner: str = "teletune"):
        self.url = url
        self.owner = owner
        self.engine = engine_for(url)
        self.version = migrate(self.engine)
        self._session = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def _tx(self) -> Iterator[Session]:
        with self._session.begin() as s:
            yield s

    def close(self) -> None:
        self.engine.dispose()

    # -- experiments -------------------------------------------------------------------------
    def add(self, row: ExperimentRow) -> ExperimentRow:
        row.owner = self.owner
        with self._tx() as s:
            s.add(row)
        return row

    def get(self, eid: str) -> ExperimentRow:
        with self._tx() as s:
            row = s.get(ExperimentRow, eid)
            if row is None:
                n = s.scalar(sa.select(sa.func.count()).select_from(ExperimentRow)) or 0
                raise NotFound(f"no experiment {eid!r}; the store has {n} experiment(s): GET /api/experiments lists them")
            return row

    def update(self, eid: str, **fields: Any) -> ExperimentRow:
        """Set ``fields`` of one experiment (unknown field names raise ``AttributeError``)."""
        cols = ExperimentRow.__table__.columns.keys()
        bad = [k for k in fields if k not in cols]
        if bad:
            raise AttributeError(f"experiments has no column {bad[0]!r}")
        with self._tx() as s:
            row = s.get(ExperimentRow, eid)
            if row is None:
                raise NotFound(f"no experiment {eid!r}")
            for k, v in fields.items():
                setattr(row, k, v)
            return row

    def delete(self, eid: str) -> None:
        with self._tx() as s:
            row = s.get(ExperimentRow, eid)
            if row is None:
                raise NotFound(f"no experiment {eid!r}")
            s.delete(row)

    def page(self, status: Sequence[str] | None = None, scenario: str | None = None,
             since: dt.datetime | None = None, until: dt.datetime | None = None,
             limit: int = 50, offset: int = 0) -> tuple[list[ExperimentRow], int]:
        """A page of experiments, newest first, and the total count that match the filters."""
        q = sa.select(ExperimentRow)
        if status:
            q = q.where(ExperimentRow.status.in_(list(status)))
        if scenario:
            q = q.where(ExperimentRow.scenario_id == scenario)
        if since is not None:
            q = q.where(ExperimentRow.created_at >= since)
        if until is not None:
            q = q.where(ExperimentRow.created_at < until)
        with self._tx() as s:
            total = s.scalar(sa.select(sa.func.count()).select_from(q.subquery())) or 0
            rows = s.scalars(q.order_by(ExperimentRow.created_at.desc(), ExperimentRow.id.desc())
                             .limit(limit).offset(offset)).all()
            return list(rows), int(total)

    def recover(self) -> list[str]:
        """Mark this owner's experiments that a dead server left running or paused as failed
        ("server stopped while running"); returns their ids."""
        with self._tx() as s:
            rows = s.scalars(sa.select(ExperimentRow).where(
                ExperimentRow.owner == self.owner, ExperimentRow.status.in_(ACTIVE))).all()
            for row in rows:
                row.status, row.reason, row.ended_at = "failed", INTERRUPTED, utcnow()
            return [r.id for r in rows]

    # -- batches ---------------------------------------------------------------------------
    def add_batch(self, row: BatchRow) -> BatchRow:
        row.owner = self.owner
        with self._tx() as s:
            s.add(row)
        return row

    def batch(self, bid: str) -> BatchRow:
        with self._tx() as s:
            row = s.get(BatchRow, bid)
            if row is None:
                n = s.scalar(sa.select(sa.func.count()).select_from(BatchRow)) or 0
                raise NotFound(f"no batch {bid!r}; the store has {n} batch(es): GET /api/batches lists them")
            return row

    def update_batch(self, bid: str, **fields: Any) -> BatchRow:
        with self._tx() as s:
            row = s.get(BatchRow, bid)
            if row is None:
                raise NotFound(f"no batch {bid!r}")
            for k, v in fields.items():
                setattr(row, k, v)
            return row

    def batches(self, limit: int = 50, offset: int = 0) -> tuple[list[BatchRow], int]:
        with self._tx() as s:
            total = s.scalar(sa.select(sa.func.count()).select_from(BatchRow)) or 0
            rows = s.scalars(sa.select(BatchRow).order_by(BatchRow.created_at.desc(), BatchRow.id.desc())
                             .limit(limit).offset(offset)).all()
            return list(rows), int(total)

    def put_run(self, bid: str, index: int, status: str, reason: str | None, params: dict[str, Any],
                metrics: dict[str, Any]) -> None:
        """One finished run, stored at once (a run already stored is kept: it is not re-run)."""
        with self._tx() as s:
            if s.get(BatchRunRow, (bid, index)) is None:
                s.add(BatchRunRow(batch_id=bid, index=index, status=status, reason=reason, params=params,
                                  metrics=metrics, finished_at=utcnow()))

    def runs(self, bid: str) -> list[BatchRunRow]:
        with self._tx() as s:
            return list(s.scalars(sa.select(BatchRunRow).where(BatchRunRow.batch_id == bid)
                                  .order_by(BatchRunRow.index)).all())

    def run_counts(self, bid: str) -> tuple[int, int]:
        """(runs done, of which failed)."""
        with self._tx() as s:
            done = s.scalar(sa.select(sa.func.count()).where(BatchRunRow.batch_id == bid)) or 0
            failed = s.scalar(sa.select(sa.func.count()).where(BatchRunRow.batch_id == bid,
                                                               BatchRunRow.status == "failed")) or 0
            return int(done), int(failed)

    def interrupted_batches(self) -> list[str]:
        """This owner's batches a stopped server left running (to resume)."""
        with self._tx() as s:
            return list(s.scalars(sa.select(BatchRow.id).where(BatchRow.owner == self.owner,
                                                               BatchRow.status == "running")).all())

    # -- user scenarios ----------------------------------------------------------------------
    def put_scenario(self, sid: str, kind: str, body: dict[str, Any]) -> None:
        with self._tx() as s:
            row = s.get(ScenarioRow, sid)
            if row is None:
                s.add(ScenarioRow(id=sid, kind=kind, body=body, created_at=utcnow()))
            else:
                row.kind, row.body = kind, body

    def get_scenario(self, sid: str) -> dict[str, Any] | None:
        with self._tx() as s:
            row = s.get(ScenarioRow, sid)
            return None if row is None else dict(row.body)

    def scenario_ids(self) -> list[str]:
        with self._tx() as s:
            return list(s.scalars(sa.select(ScenarioRow.id).order_by(ScenarioRow.id)).all())

    def delete_scenario(self, sid: str) -> bool:
        with self._tx() as s:
            row = s.get(ScenarioRow, sid)
            if row is None:
                return False
            s.delete(row)
            return True


__all__ = ["ACTIVE", "FINAL", "INTERRUPTED", "STATUSES", "ExperimentRow", "NotFound", "ScenarioRow", "Store",
           "engine_for", "migrate", "utcnow"]
