"""The shipped RL agent as a controller: an SB3 model behind the project's ``predict()`` interface.

:class:`RLController` loads an agent directory written by ``cspr train`` (``model.zip``,
``vecnormalize.pkl``, ``config.yml``) and applies to raw ``CSPR-v0`` observations exactly what
the training wrappers applied (:class:`cspr_gym.wrappers.TrackingFeatures`, SB3's
``VecNormalize`` statistics, :class:`cspr_gym.wrappers.Residual`), so ``cspr evaluate
--controller rl`` runs it on any scenario without training and without the wrappers.

The agent decides every ``frame_skip`` control periods (its training period) and holds the
torque in between, exactly as the training env did; it expects to be called once per control
period (an env with ``frame_skip=1``, as ``cspr evaluate`` builds), or pass ``call_period``.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cspr_gym.params import RobotParams
from cspr_gym.wrappers import Residual, TrackingFeatures, wrapper_specs

from .base import Controller, FloatArray

#: The agent shipped with the package (its ``config.yml``, ``command.txt`` and ``metrics.json`` say how it was made).
DEFAULT_AGENT = Path(__file__).resolve().parent / "agents" / "ppo-residual"
#: Wrappers that only shape the training reward: nothing to apply at deployment.
TRAINING_ONLY_WRAPPERS = ("cspr_gym.wrappers.AliveBonus",)


class RLController(Controller):
    """An SB3 agent trained by ``cspr train`` (default: the shipped one), as a controller.

    Arguments: the *nominal* robot, the env's ``observation_structure``, ``agent``: the agent
    directory (``model.zip``, ``vecnormalize.pkl`` if trained with normalization, ``config.yml``),
    and ``call_period``: time between two ``predict`` calls (s; default the control period).
    """

    name = "rl"
    #: A reading forward kinematics could not resolve (a slack cable) may be non-finite; the
    #: features handle it, as they did in training.
    require_finite = False

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        agent: str | Path = DEFAULT_AGENT,
        call_period: float | None = None,
    ) -> None:
        super().__init__(params, observation_structure)
        directory = Path(agent)
        config_path = directory / "config.yml"
        if not config_path.is_file():
            raise ValueError(f"agent directory {str(directory)!r} has no config.yml (written by cspr train)")
        config = yaml.safe_load(config_path.read_text())
        self.config = config
        env_kwargs = dict(config.get("env_kwargs") or {})
        for key in ("preview_steps", "preview_stride"):
            if int(env_kwargs.get(key, 0 if key == "preview_steps" else 1)) != (0 if key == "preview_steps" else 1):
                raise ValueError(f"the agent was trained with {key}={env_kwargs[key]}; RLController supports none")
        frame_skip = int(env_kwargs.get("frame_skip", 1))
        period = params.control_period if call_period is None else float(call_period)
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"call_period must be a positive time (s), got {call_period!r}")
        ratio = frame_skip * params.control_period / period
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"the agent acts every {frame_skip * params.control_period} s; call_period {period} s must divide it"
            )
        #: ``predict`` calls per agent decision.
        self.hold = round(ratio)
        agent_period = frame_skip * params.control_period

        self.features: TrackingFeatures | None = None
        self.residual: Residual | None = None
        self.rescale: tuple[float, float] | None = None
        for name, kwargs in wrapper_specs(config.get("env_wrapper")):
            short = name.rpartition(".")[2]
            if name in TRAINING_ONLY_WRAPPERS:
                continue
            if short == "ResidualFeedForward":
                self.residual = Residual(params, observation_structure, **kwargs)
            elif short == "TrackingErrorObservation":
                self.features = TrackingFeatures(observation_structure, agent_period, **kwargs)
            elif short == "RescaleAction":
                self.rescale = (float(kwargs.get("min_action", -1.0)), float(kwargs.get("max_action", 1.0)))
            else:
                raise ValueError(f"RLController cannot reproduce the training wrapper {name!r}")

        try:
            from stable_baselines3 import PPO, SAC, TD3
        except ImportError as exc:
            raise ImportError(
                f"the RL controller needs Stable-Baselines3 and torch: pip install 'cspr-gym[rl]' ({exc})"
            ) from exc

        algo = str(config.get("args", {}).get("algo", "sac"))
        algos: dict[str, Any] = {"sac": SAC, "td3": TD3, "ppo": PPO}
        if algo not in algos:
            raise ValueError(f"agent algo must be one of {sorted(algos)}, got {algo!r}")
        model_path = directory / "model.zip"
        if not model_path.is_file():
            raise ValueError(f"agent directory {str(directory)!r} has no model.zip")
        self.model = algos[algo].load(str(model_path), device="cpu")
        self.normalizer: Any = None
        stats = directory / "vecnormalize.pkl"
        if config.get("normalize"):
            if not stats.is_file():
                raise ValueError(f"agent directory {str(directory)!r} has no vecnormalize.pkl")
            with stats.open("rb") as fh:
                self.normalizer = pickle.load(fh)  # SB3's VecNormalize, without its env
        self._count = 0
        self._torque = np.zeros(3)

    def reset(self) -> None:
        """Start an episode: zero the integral, decide at the next call."""
        super().reset()
        self._count = 0
        if self.features is not None:
            self.features.reset()

    def clone(self) -> RLController:
        """A twin sharing the (read-only) network and statistics, with its own episode state."""
        import copy

        twin = copy.copy(self)
        twin._batch = []
        twin.features = copy.deepcopy(self.features)
        twin.compute_times = []
        twin.reset()
        return twin

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m): a new decision every ``hold`` calls, held in between."""
        if self._count % self.hold == 0:
            raw = np.zeros(self.observation_size)
            for name, sl in self.observation_structure.items():
                raw[sl] = obs[name]
            self._torque = self.torques(raw)
        self._count += 1
        return self._torque.copy()

    def torques(self, raw: FloatArray) -> FloatArray:
        """One decision of the agent for a raw flat observation (N·m)."""
        x = self.features(raw) if self.features is not None else raw.astype(np.float32)
        if self.normalizer is not None:
            x = self.normalizer.normalize_obs(x[None])[0]
        action, _ = self.model.predict(x.astype(np.float32), deterministic=True)
        a = np.asarray(action, dtype=np.float64).reshape(3)
        if self.residual is not None:
            feedforward, correction = self.residual.torques(raw, a)
            return np.asarray(feedforward + correction, dtype=np.float64)
        if self.rescale is not None:  # RescaleAction: [lo, hi] → the env's torque box
            lo, hi = self.rescale
            limit = self.params.motor_torque_limit
            return np.asarray(-limit + (a - lo) * (2.0 * limit / (hi - lo)), dtype=np.float64)
        return a


def load_agent(
    agent: str | Path = DEFAULT_AGENT,
    scenario: str | None = None,
    n_envs: int = 1,
    seed: int = 0,
    **env_kwargs: Any,
) -> tuple[Any, Any]:
    """An agent as a Stable-Baselines3 model, with a ``VecEnv`` wrapped exactly as it was trained.

    ``model, env = load_agent()`` gives the shipped agent and a ``DummyVecEnv`` of ``n_envs``
    ``CSPR-v0`` envs (seeded ``seed + i``) in the agent's ``env_kwargs`` (its ``frame_skip``), then
    ``Monitor`` and the ``env_wrapper`` chain of its ``config.yml``, then its ``VecNormalize``
    statistics frozen (``training=False``, rewards not normalized), so
    ``stable_baselines3.common.evaluation.evaluate_policy(model, env)`` runs it as trained.

    Parameters
    ----------
    agent
        Agent directory written by ``cspr train`` / ``cspr agent-report``.
    scenario
        Named world (:mod:`cspr_gym.scenarios`); default: the one the agent was trained in.
    n_envs, seed
        Number of envs and the seed of the first.
    **env_kwargs
        ``CSPR-v0`` options over the agent's, e.g. ``reference="circle"`` (the agent trained on
        ``"random"`` paths).
    """
    import gymnasium as gym
    from stable_baselines3 import PPO, SAC, TD3
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from cspr_gym.scenarios import scenario_env_kwargs
    from cspr_gym.wrappers import apply_wrappers

    directory = Path(agent)
    config_path = directory / "config.yml"
    if not config_path.is_file():
        raise ValueError(f"agent directory {str(directory)!r} has no config.yml (written by cspr train)")
    config = yaml.safe_load(config_path.read_text())
    algos: dict[str, Any] = {"sac": SAC, "td3": TD3, "ppo": PPO}
    algo = str(config.get("args", {}).get("algo", "sac"))
    if algo not in algos:
        raise ValueError(f"{str(config_path)!r}: algo must be one of {sorted(algos)}, got {algo!r}")
    world = scenario if scenario is not None else config.get("scenario") or "nominal"
    kwargs = {**scenario_env_kwargs(world), **dict(config.get("env_kwargs") or {}), **env_kwargs}
    wrappers = config.get("env_wrapper")
    venv: Any = make_vec_env(
        lambda **kw: gym.make(str(config.get("env_id", "CSPR-v0")), **kw),
        n_envs=n_envs,
        seed=seed,
        env_kwargs=kwargs,
        wrapper_class=lambda env: apply_wrappers(env, wrappers),
        vec_env_cls=DummyVecEnv,
    )
    stats = directory / "vecnormalize.pkl"
    if config.get("normalize"):
        if not stats.is_file():
            raise ValueError(f"agent directory {str(directory)!r} has no vecnormalize.pkl")
        venv = VecNormalize.load(str(stats), venv)
        venv.training = False
        venv.norm_reward = False
    model_path = directory / "model.zip"
    if not model_path.is_file():
        raise ValueError(f"agent directory {str(directory)!r} has no model.zip")
    model = algos[algo].load(str(model_path), env=venv, device="cpu")
    return model, venv
