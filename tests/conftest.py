"""Hypothesis profiles: derandomised in CI (CI=true), so a run there is repeatable; no
per-example deadline anywhere (a loaded 2-core machine makes timings meaningless here:
speed lives in the benchmarks)."""

import os

from hypothesis import settings

settings.register_profile("dev", deadline=None)
settings.register_profile("ci", derandomize=True, deadline=None)
settings.load_profile("ci" if os.environ.get("CI", "").lower() == "true" else "dev")


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _log_key(tmp_path_factory, monkeypatch):
    """Each test's event logs use a key of its own (never the user's ~/.config/stitch one);
    consoles started as processes inherit it through the environment."""
    monkeypatch.setenv("STITCH_LOG_KEY", str(tmp_path_factory.mktemp("key") / "log.key"))
