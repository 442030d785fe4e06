"""The REST API (FastAPI): validates, stores and forwards typed commands through
:class:`server.lab.Lab`. It never computes control. OpenAPI at ``/docs`` and
``/openapi.json``, with a response model for every route (:mod:`server.api.models`).

Routes (names kept stable for scripts): ``/api/health``, ``/api/dashboard``, ``/api/robots``,
``/api/controllers``, ``/api/scenarios[/{id}]``, ``/api/experiments[/{id}[/start|pause|resume|
stop|reset_fault|gains|walls|operator|lease/release|data|figure.png|stream]]``, ``/api/estop``,
``/api/batches[/{id}[/cancel|results|figures/{metric}.png]]``; one router per resource.
"""

from .app import MAX_BODY, create_app

__all__ = ["MAX_BODY", "create_app"]
