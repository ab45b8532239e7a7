"""schemathesis against the ASGI app in process: every generated request (valid and not,
with and without the token) gets a documented status, media type and body; no 5xx."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.python import asgi

from console.app import ConsoleConfig, create_app
from tests.console_fakes import FakeRun, fake_bundle
from tests.test_api import AUTH, TOKEN

_TMP = Path(tempfile.mkdtemp(prefix="stitch-schemathesis-"))
_RUN = FakeRun(step_delay_s=0.005, ticks_per_subtask=2, n_sutures=3)
APP = create_app(ConsoleConfig(
    db_path=_TMP / "log.db", key_path=_TMP / "log.key", token=TOKEN, viser_port=None,
    presence_timeout_s=3600.0, allow_hosts=(asgi.HOST,), build_run=lambda _c: fake_bundle(_RUN)))
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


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
