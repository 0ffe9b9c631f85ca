"""rpg_trajectory_evaluation-style trajectory metrics: association, alignment, ATE, relative errors, NEES.

`from toolkit.evaluate import evaluate, Evaluation` (loaded lazily, so importing the package is cheap).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from toolkit.evaluate.api import Evaluation, evaluate

__all__ = ["Evaluation", "evaluate"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from toolkit.evaluate import api

        return getattr(api, name)
    raise AttributeError(f"module 'toolkit.evaluate' has no attribute {name!r}")
