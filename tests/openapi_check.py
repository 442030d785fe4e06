"""Every JSON answer a test gets from a real server, checked against the server's own OpenAPI
document (``/openapi.json``): an httpx response hook finds the route's operation and the
schema of the status code's response, and validates the body (JSON Schema 2020-12, through
jsonschema_rs). A body that does not match its schema, or a JSON answer of a route with no
schema for its status, fails the test that got it."""

from __future__ import annotations

import json
import re
from typing import Any

import httpx
import jsonschema_rs


class Conformance:
    """The checker of one server's answers; ``checked`` counts (method, path template, status)
    of the bodies validated so far."""

    def __init__(self, doc: dict[str, Any]):
        self.doc = doc
        self.routes: list[tuple[re.Pattern[str], str, dict[str, Any]]] = []
        for template, item in doc["paths"].items():
            rx = re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)) + "$")
            self.routes.append((rx, template, item))
        self.routes.sort(key=lambda r: r[1].count("{"))  # literal paths before templated ones
        self._validators: dict[str, Any] = {}
        self.checked: dict[tuple[str, str, int], int] = {}

    @classmethod
    def of(cls, url: str) -> Conformance:
        return cls(httpx.get(url + "/openapi.json", timeout=30).json())

    def operation(self, method: str, path: str) -> tuple[str, dict[str, Any]] | None:
        for rx, template, item in self.routes:
            if rx.match(path) and method.lower() in item:
                return template, item[method.lower()]
        return None

    def schema(self, op: dict[str, Any], status: int, media: str) -> dict[str, Any] | None:
        responses = op.get("responses", {})
        r = responses.get(str(status)) or responses.get(f"{status // 100}XX") or responses.get("default")
        if r is None:
            return None
        content = r.get("content", {})
        entry = content.get(media)
        return None if entry is None else entry.get("schema")

    def validate(self, method: str, path: str, status: int, media: str, body: Any) -> str | None:
        """None when ``body`` matches; else what is wrong."""
        found = self.operation(method, path)
        if found is None:
            return None  # not a route of the document (/docs, a 404 of an unknown path)
        template, op = found
        schema = self.schema(op, status, media)
        if schema is None:
            return f"{method} {template} answered {status} with {media}, which its OpenAPI entry does not describe"
        key = json.dumps(schema, sort_keys=True)
        v = self._validators.get(key)
        if v is None:
            v = self._validators[key] = jsonschema_rs.Draft202012Validator({**schema, "components": self.doc.get(
                "components", {})})
        errors = [f"{e.instance_path}: {e.message}" for e in v.iter_errors(body)][:5]
        if errors:
            return f"{method} {template} {status}: the body does not match its schema: {errors}"
        k = (method.upper(), template, status)
        self.checked[k] = self.checked.get(k, 0) + 1
        return None

    def hook(self, response: httpx.Response) -> None:
        """The httpx response hook: raises AssertionError for a body off its schema."""
        if response.status_code == 204:  # no content: none may be sent, nor its type
            response.read()
            assert not response.content and "content-type" not in response.headers, response.headers
            return
        media = response.headers.get("content-type", "").split(";")[0].strip()
        if media != "application/json":
            return
        response.read()
        try:
            body = response.json()
        except ValueError:
            raise AssertionError(f"{response.request.method} {response.request.url.path}: not JSON") from None
        problem = self.validate(response.request.method, response.request.url.path, response.status_code, media,
                                body)
        if problem is not None:
            raise AssertionError(problem)


def client(url: str, **kw: Any) -> tuple[httpx.Client, Conformance]:
    """An httpx client whose every JSON answer is checked against the server's document."""
    check = Conformance.of(url)
    return httpx.Client(base_url=url, event_hooks={"response": [check.hook]}, **kw), check
