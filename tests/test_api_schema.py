"""schemathesis against the ASGI app in process: every generated request (valid and not,
with and without the token) gets a documented status, media type and body; no 5xx."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.python import asgi
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from console.app import ConsoleConfig, create_app
from tests.console_fakes import FakeRun, fake_bundle
from tests.test_api import AUTH, TOKEN

_TMP = Path(tempfile.mkdtemp(prefix="stitch-schemathesis-"))
_RUN = FakeRun(step_delay_s=0.005, ticks_per_subtask=2, n_sutures=3)
APP = create_app(ConsoleConfig(
    db_path=_TMP / "log.db", key_path=_TMP / "log.key", token=TOKEN, viser_port=None,
    presence_timeout_s=3600.0, allow_hosts=(asgi.HOST,), build_run=lambda _c: fake_bundle(_RUN)))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)
CONFORMANCE = [not_a_server_error, status_code_conformance, content_type_conformance,
               response_schema_conformance]


@pytest.fixture(scope="module", autouse=True)
def _stop_the_console():
    yield
    asgi.shutdown_lifespans()  # the ordered shutdown: the robot holds


@schema.parametrize()
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_conforms_with_the_token(case):
    case.call_and_validate(headers=AUTH)


@schema.parametrize()
@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_conforms_without_the_token(case):
    case.call_and_validate()


@schema.parametrize()
@settings(max_examples=3, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_conforms_from_a_foreign_host(case):
    """DNS rebinding: the guard answers 400 (a pause still holds, 200), as documented. Only the
    conformance checks: the guard refuses valid data by design, and before the router's 405."""
    response = case.call(headers={**AUTH, "host": "evil.com"})
    case.validate_response(response, checks=CONFORMANCE)
    pause = (case.method.upper(), case.path) == ("POST", "/api/pause")
    assert response.status_code == (200 if pause else 400), (case.method, case.path, response.text)


def _operations(spec: dict) -> list[tuple[str, str, dict]]:
    return [(path, method, op) for path, ops in spec["paths"].items() for method, op in ops.items()]


def _refs(node) -> list[str]:
    if isinstance(node, dict):
        return [node["$ref"]] if "$ref" in node else [r for v in node.values() for r in _refs(v)]
    return [r for v in node for r in _refs(v)] if isinstance(node, list) else []


def test_the_document_lists_every_code_and_media_type_the_app_answers_with():
    """Walk the OpenAPI document: on every operation, of every module, the guard's 400 (not
    pause: it always holds) and 403 (state-changing ones), the router's 405, each with its
    media type; asking each route the way that gets those codes gets exactly them."""
    from starlette.testclient import TestClient

    spec = APP.openapi()
    http = TestClient(APP)  # no lifespan: the guard and the router answer before any route
    ops = _operations(spec)
    assert {"/api/progress", "/api/config", "/api/frames/left.jpg", "/api/status"} <= {p for p, _, _ in ops}
    components = spec["components"]["schemas"]
    assert all(r.removeprefix("#/components/schemas/") in components for r in _refs(spec))
    for path, method, op in ops:
        codes = op["responses"]
        where = f"{method.upper()} {path}"
        assert all(r.get("content") for c, r in codes.items() if c != "304"), where
        pause = path == "/api/pause"
        asked = {"405": http.request(next(m for m in ("put", "delete", "patch") if m not in
                                          spec["paths"][path]), path)}
        if not pause:
            asked["400"] = http.request(method, path, headers={"host": "evil.com"})
            if method != "get":
                asked["403"] = http.request(method, path, headers={"origin": "http://evil.com"})
        else:
            assert not {"400", "401", "403", "422"} & set(codes), codes  # never refused
        for code, r in asked.items():
            assert str(r.status_code) == code and code in codes, (where, code, r.status_code)
            assert r.headers["content-type"] in codes[code]["content"], (where, code)
            assert r.json()["detail"]["error"] in ("bad_host", "cross_origin", "method_not_allowed")
    jpeg = spec["paths"]["/api/frames/left.jpg"]["get"]["responses"]
    assert set(jpeg["200"]["content"]) == {"image/jpeg"}
    for code in ("400", "404", "503"):
        assert jpeg[code]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorReply"}
    for path in ("/api/events", "/api/metrics"):
        assert {"application/json", "text/csv"} <= set(spec["paths"][path]["get"]["responses"]["200"]["content"])
