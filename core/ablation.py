"""Does a set of Table I rows order as the paper's ablation does?

The paper's Table I claims, in average sutures, stitch2 > no-ekf > stitch1 and
stitch2 > no-thread; issue 13 asks that stitch2's 95 % interval not overlap stitch1's. Each
claim is checked on the rows given (the figures of one setup, or of a pooled sweep): a claim
holds only if strictly so (a tie does not), and a claim whose methods were not run is listed
as missing, so a partial run never reads as a pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

# (better, worse): the paper's order in average sutures
PAPER_ORDER: tuple[tuple[str, str], ...] = (("stitch2", "no-ekf"), ("no-ekf", "stitch1"), ("stitch2", "no-thread"))
# (higher, lower): methods whose 95 % intervals of average sutures must not overlap
SEPARATED: tuple[tuple[str, str], ...] = (("stitch2", "stitch1"),)


@dataclass(frozen=True)
class OrderCheck:
    """One claim: ``better``'s figure above ``worse``'s (``kind`` 'mean'), or its interval's
    lower end above ``worse``'s upper end (``kind`` 'interval')."""

    kind: str
    better: str
    worse: str
    better_value: float  # the mean, or the lower end of the interval
    worse_value: float  # the mean, or the upper end of the interval
    holds: bool

    def to_dict(self) -> dict:
        return {"claim": f"{self.better} > {self.worse}" + (" (95 % intervals apart)" if self.kind == "interval" else ""),
                "kind": self.kind, "better": self.better, "worse": self.worse,
                "better_value": self.better_value, "worse_value": self.worse_value, "holds": self.holds}


@dataclass(frozen=True)
class AblationOrder:
    """The claims checked, and those that could not be (a method not run, or no interval)."""

    checks: tuple[OrderCheck, ...]
    missing: tuple[str, ...]

    @property
    def holds(self) -> bool:
        """Every claim checked and holding."""
        return not self.missing and all(c.holds for c in self.checks)

    def to_dict(self) -> dict:
        return {"orders_as_paper": self.holds, "checks": [c.to_dict() for c in self.checks],
                "missing": list(self.missing)}


def ablation_order(rows: Mapping[str, Mapping], intervals: Mapping[str, Mapping] | None = None,
                   key: str = "avg_sutures",
                   order: Sequence[tuple[str, str]] = PAPER_ORDER,
                   separated: Sequence[tuple[str, str]] = SEPARATED) -> AblationOrder:
    """Check ``order`` on ``rows[method][key]`` and ``separated`` on ``intervals[method][key]``
    (``[lo, hi]``, as ``core.metrics.bootstrap_intervals`` gives; None: intervals unchecked
    and listed as missing)."""
    checks, missing = [], []
    for a, b in order:
        va, vb = (rows.get(m, {}).get(key) for m in (a, b))
        if va is None or vb is None:
            missing.append(f"{a} > {b}")
            continue
        checks.append(OrderCheck("mean", a, b, float(va), float(vb), float(va) > float(vb)))
    for a, b in separated:
        ia = (intervals or {}).get(a, {}).get(key)
        ib = (intervals or {}).get(b, {}).get(key)
        if not ia or not ib:
            missing.append(f"{a} > {b} (95 % intervals apart)")
            continue
        checks.append(OrderCheck("interval", a, b, float(ia[0]), float(ib[1]), float(ia[0]) > float(ib[1])))
    return AblationOrder(tuple(checks), tuple(missing))
