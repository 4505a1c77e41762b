"""The one controller interface: Stable-Baselines3's ``predict`` plus ``reset``.

A controller is built from the *nominal* robot parameters and the env's
``observation_structure``; it never reads the env's internals. Anything with this ``predict``
can be run by SB3's ``evaluate_policy``, by ``cspr evaluate`` and by the leaderboard.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from cspr_gym.params import RobotParams

FloatArray = NDArray[np.float64]


@runtime_checkable
class PolicyPredictor(Protocol):
    """SB3's ``PolicyPredictor`` protocol (``stable_baselines3.common.type_aliases``)."""

    def predict(
        self,
        observation: NDArray[Any],
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[Any], tuple[NDArray[Any], ...] | None]:
        """Action(s) for observation(s), and the recurrent state (None here)."""
        ...


class Controller:
    """Base class of the project's controllers: unpacks observations, handles batches.

    Subclasses implement :meth:`control` for one observation (float64, already split into the
    named blocks of ``observation_structure``) and may override :meth:`reset`. ``predict``
    accepts one observation ``(D,)`` or a batch ``(N, D)`` (as SB3's ``evaluate_policy`` sends);
    a batch is served by one controller instance per row, so per-episode state stays separate.
    """

    #: Name under which the controller appears in tables.
    name: str = "controller"
    #: Reject observations with NaN or inf (a controller that handles them itself sets False).
    require_finite: bool = True

    def __init__(self, params: RobotParams, observation_structure: dict[str, slice]) -> None:
        if not isinstance(params, RobotParams):
            raise ValueError(f"params must be a RobotParams (the nominal robot), got {type(params).__name__}")
        required = {"position", "velocity", "reference_position", "reference_velocity", "reference_acceleration"}
        missing = required - set(observation_structure)
        if missing:
            raise ValueError(f"observation_structure lacks {sorted(missing)}; it has {sorted(observation_structure)}")
        self.params = params
        self.observation_structure = dict(observation_structure)
        self.observation_size = max(s.stop for s in observation_structure.values())
        self._batch: list[Controller] = []
        #: Wall time of each ``control`` call of the current episode (s).
        self.compute_times: list[float] = []

    # --- to implement ---------------------------------------------------------------------
    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m) for one observation split into named blocks."""
        raise NotImplementedError

    def control_observation(self, observation: NDArray[np.float64]) -> FloatArray:
        """Motor torques (N·m) for one flat float64 observation: :meth:`control` of its blocks
        (a controller with a compiled step overrides this to skip the split)."""
        return self.control(self.split(observation))

    def reset(self) -> None:
        """Forget the episode (integrators, last tensions, timings)."""
        self.compute_times = []
        for c in self._batch:
            c.reset()

    # --- SB3 interface ----------------------------------------------------------------------
    def split(self, observation: NDArray[Any]) -> dict[str, FloatArray]:
        """One flat observation as named float64 blocks."""
        obs = np.asarray(observation, dtype=np.float64)
        return {name: obs[sl] for name, sl in self.observation_structure.items()}

    def _check(self, observation: NDArray[Any]) -> NDArray[np.float64]:
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape[-1:] != (self.observation_size,) or obs.ndim > 2:
            raise ValueError(
                f"observation must have shape ({self.observation_size},) or (N, {self.observation_size}), "
                f"got {obs.shape}"
            )
        if self.require_finite and not np.all(np.isfinite(obs)):
            raise ValueError("observation contains NaN or inf")
        return obs

    def _timed_control(self, observation: NDArray[np.float64]) -> FloatArray:
        import time

        t0 = time.perf_counter()
        torque = self.control_observation(observation)
        self.compute_times.append(time.perf_counter() - t0)
        return torque

    def predict(
        self,
        observation: NDArray[Any],
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[Any] | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[Any], tuple[NDArray[Any], ...] | None]:
        """SB3-style predict: float32 torques (N·m) of shape (3,) or (N, 3); no recurrent state."""
        obs = self._check(observation)
        if obs.ndim == 1:
            if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
                self.reset()
            return self._timed_control(obs).astype(np.float32), None
        while len(self._batch) < obs.shape[0]:
            self._batch.append(self.clone())
        starts = np.zeros(obs.shape[0], bool) if episode_start is None else np.asarray(episode_start, bool)
        actions = np.empty((obs.shape[0], 3), dtype=np.float32)
        for i in range(obs.shape[0]):
            if starts[i]:
                self._batch[i].reset()
            actions[i] = self._batch[i]._timed_control(obs[i])
        return actions, None

    def clone(self) -> Controller:
        """A fresh controller with the same configuration (for batched predict)."""
        import copy

        twin = copy.deepcopy(self)
        twin._batch = []
        twin.reset()
        return twin
