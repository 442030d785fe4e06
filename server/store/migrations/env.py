"""Alembic's environment for the teletune store: always run online, on the connection that
:func:`server.store.migrate` passes in ``config.attributes["connection"]``."""

from alembic import context

from server.store import Base

config = context.config
connection = config.attributes.get("connection")
if connection is None:  # pragma: no cover - the store always passes its connection
    raise RuntimeError("run the store's migrations through server.store.migrate(engine)")
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                  compare_type=True)
with context.begin_transaction():
    context.run_migrations()
