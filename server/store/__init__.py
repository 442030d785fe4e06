"""What is kept: the store of experiments, batches and user scenarios (:mod:`.db`, SQLite or
PostgreSQL through SQLAlchemy, its schema versioned by the Alembic scripts in ``migrations/``),
the MCAP recordings (:mod:`.recording`) and their exports (:mod:`.exports`: CSV, MAT, Parquet,
JSON, a window of the MCAP file), the named columns of a record (:mod:`.layout`), and the
summary figures drawn from them (:mod:`.figure`)."""

from .db import (
    ACTIVE,
    FINAL,
    INTERRUPTED,
    STATUSES,
    Base,
    BatchRow,
    ExperimentRow,
    NotFound,
    ScenarioRow,
    Store,
    UTCDateTime,
    engine_for,
    migrate,
    utcnow,
)

__all__ = ["ACTIVE", "FINAL", "INTERRUPTED", "STATUSES", "Base", "BatchRow", "ExperimentRow", "NotFound", "ScenarioRow",
           "Store", "UTCDateTime", "engine_for", "migrate", "utcnow"]
