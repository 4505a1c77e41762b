"""Controller names → factories; ``make_controller`` is how evaluation and the leaderboard build them.

A name is either one of ``CONTROLLERS`` or ``package.module:ClassName`` for a user's own class,
constructed as ``ClassName(params, observation_structure)``. Add a controller in one place: here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from cspr_gym.params import RobotParams

from baselines.base import PolicyPredictor

Factory = Callable[[RobotParams, dict[str, slice]], PolicyPredictor]


def _feedforward(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from baselines.feedforward import FeedForward

    return FeedForward(params, structure)


#: name → factory(nominal params, observation_structure).
CONTROLLERS: dict[str, Factory] = {
    "feedforward": _feedforward,
}


def make_controller(name: str, params: RobotParams, observation_structure: dict[str, slice]) -> Any:
    """Build a controller by name (see ``CONTROLLERS``) or by ``package.module:ClassName``."""
    if name in CONTROLLERS:
        return CONTROLLERS[name](params, observation_structure)
    if ":" in name:
        module_name, _, class_name = name.partition(":")
        try:
            cls = getattr(importlib.import_module(module_name), class_name)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"cannot load controller {name!r}: {exc}") from exc
        controller = cls(params, observation_structure)
        if not callable(getattr(controller, "predict", None)):
            raise ValueError(f"controller {name!r} has no predict(observation, state, episode_start, deterministic)")
        return controller
    raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)} or 'package.module:ClassName'")
