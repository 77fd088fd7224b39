"""How a search scores a (query, template) pair: the one object every search takes.

``Scoring(delta, use_mask=True, use_occlusion=True)`` states the paper's score (Sec. 3.2-3.3,
``matcher.search.similarity``) and its ablation switches:

* ``delta``: Sim*'s occlusion threshold (Eq. 6), a cosine in ``[0, 1)``: a cell whose similarity
  is at most ``delta`` counts as occluded and adds nothing (still divided by the number of mask
  cells). At 1 every cell would be occluded and every score 0, so 1 and above, negative values
  and NaN are refused (:func:`check_delta`).
* ``use_occlusion``: False scores by Sim (Eq. 4), every mask cell counting; ``delta`` is then
  carried along unused (the ablation rows of ``matcher.eval`` keep the run's).
* ``use_mask``: False counts every cell of the grid, not the template mask M's only.

The default delta is the checkpoint's: ``config.json`` ``search.delta`` (written by
``scripts/export_frozen.py`` for the shipped models), else the paper's ``DEFAULT_DELTA`` = 0.2
(:func:`checkpoint_scoring`). Every entry point can set another: ``matcher.eval --delta``,
``matcher.predict --delta``, ``PoseEstimator(..., scoring=...)`` or ``delta=``.
"""

from __future__ import annotations

import dataclasses
import math

DEFAULT_DELTA = 0.2  # the paper's


def check_delta(delta: float, what: str = "delta") -> float:
    """``delta`` as a float if it is a usable Sim* threshold (a cosine in [0, 1)); else
    ValueError naming ``what`` (the argument or key the value came from)."""
    try:
        value = float(delta)
    except (TypeError, ValueError):
        value = math.nan  # refused below, naming the value as given
    if math.isnan(value) or not 0.0 <= value < 1.0:
        raise ValueError(f"{what} {delta}: Sim*'s occlusion threshold is a cosine in [0, 1)")
    return value


@dataclasses.dataclass(frozen=True)
class Scoring:
    """Sim* at ``delta`` (default switches), Sim (``use_occlusion=False``), either without M."""

    delta: float
    use_mask: bool = True
    use_occlusion: bool = True

    def __post_init__(self):
        object.__setattr__(self, "delta", check_delta(self.delta))
        for name in ("use_mask", "use_occlusion"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"Scoring.{name} must be a bool, got {getattr(self, name)!r}")

    def replace(self, **changes) -> Scoring:
        """This scoring with some fields changed (checked again)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict:
        """JSON-ready, for reports."""
        return {"delta": self.delta, "use_mask": self.use_mask,
                "use_occlusion": self.use_occlusion}


SIM_STAR = Scoring(DEFAULT_DELTA)  # the paper's Sim* with its delta


def scoring_arg(delta: float, what: str = "--delta") -> Scoring:
    """The Scoring of a command-line ``delta``; a bad value is a ValueError naming ``what``."""
    return Scoring(check_delta(delta, what))


def checkpoint_scoring(config: dict) -> Scoring:
    """The default Scoring of a checkpoint whose ``config.json`` is ``config``: Sim* at its
    ``search.delta``, else at ``DEFAULT_DELTA``; a bad value is a ValueError naming the key."""
    search = config.get("search") or {}
    if not isinstance(search, dict):
        raise ValueError(f"search {search!r}: not an object such as {{\"delta\": 0.2}}")
    if "delta" not in search:
        return SIM_STAR
    return Scoring(check_delta(search["delta"], "search.delta"))
