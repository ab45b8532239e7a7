"""Reading a run's snapshot, whether the run gave a dataclass (the controller's ``RunStatus``)
or a plain dict (a test double): one accessor for the session and the views."""

from __future__ import annotations

from typing import Any


def get(obj: Any, name: str, default: Any = None) -> Any:
    """``obj.name`` or ``obj[name]``; ``default`` when absent or ``obj`` is None."""
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)
