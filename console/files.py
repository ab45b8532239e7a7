"""File reading and writing shared by the commands: clear UserErrors, nothing half-written."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from console.errors import UserError


def load_scenario(path: str | os.PathLike | None):
    """Read and validate a scenario file (None = all defaults); errors name file and key."""
    from core.scenario import Scenario, ScenarioError, parse_scenario

    if path is None:
        return Scenario()
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise UserError(f"{p}: scenario file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: cannot read the scenario ({exc})") from None
    try:
        return parse_scenario(text)
    except ScenarioError as exc:
        raise UserError(f"{p}: {exc}") from None


def write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as JSON, creating parent folders; atomic (temp file + rename)."""
    p = Path(path)
    try:
        text = json.dumps(obj, indent=indent, allow_nan=False) + "\n"
    except ValueError as exc:  # NaN/inf would make invalid JSON
        raise UserError(f"cannot write {p}: {exc}") from exc
    tmp = p.with_name(p.name + ".tmp")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text)
        os.replace(tmp, p)
    except OSError as exc:
        raise UserError(f"cannot write {p}: {exc.strerror or exc}") from exc
