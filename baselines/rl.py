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

from cspr_gym.bounded_residual import BoundedFeedback
from cspr_gym.params import RobotParams
from cspr_gym.wrappers import Residual, TrackingFeatures, wrapper_specs

from .base import Controller, FloatArray

#: The agents shipped with the package (their ``config.yml``, ``command.txt`` and ``metrics.json`` say how
#: they were made): ``rl`` is the first one (residual on the feed-forward, smooth paths only), ``rl-bounded``
#: the one trained on the training distribution with the bounds in the learning problem.
AGENTS_DIR = Path(__file__).resolve().parent / "agents"
DEFAULT_AGENT = AGENTS_DIR / "ppo-residual"
BOUNDED_AGENT = AGENTS_DIR / "ppo-bounded"
#: ``rl-mpc``: a residual on ``mpc-ff``'s command (cspr_gym.baselines.residual, docs/rl.md).
MPC_AGENT = AGENTS_DIR / "ppo-mpc"
#: ``rl-supervisor``: a learned blend of mpc-ff, mpc-guarantee and pid-bounded (cspr_gym.baselines.supervisor).
SUPERVISOR_AGENT = AGENTS_DIR / "ppo-supervisor"
#: Wrappers that only shape the training reward or choose its paths: nothing to apply at deployment.
TRAINING_ONLY_WRAPPERS = (
    "cspr_gym.wrappers.AliveBonus",
    "cspr_gym.bounded_residual.PlantBoundsCost",
    "cspr_gym.bounded_residual.LogTrackingReward",
    "cspr_gym.training_paths.TrainingPaths",
)


class RLController(Controller):
    """An SB3 agent trained by ``cspr train`` (default: the shipped one), as a controller.

    Arguments: the *nominal* robot, the env's ``observation_structure``, ``agent``: the agent
    directory (``model.zip``, ``vecnormalize.pkl`` if trained with normalization, ``config.yml``),
    ``call_period``: time between two ``predict`` calls (s; default the control period), and
    ``base_only``: run the agent's residual transform with a zero action, without the network (what
    the agent starts from: the feed-forward for ``rl``, the bounded PD law for ``rl-bounded``), and
    ``transform_options``: options of the action transform at deployment over those of its training
    wrapper in ``config.yml`` (e.g. ``{"fall_ratio": 0.5}`` for ``rl-supervisor``'s fall limit; only
    for a wrapper with a ``controller_transform``), the weights as trained.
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
        base_only: bool = False,
        transform_options: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(params, observation_structure)
        if transform_options is not None and not (
            isinstance(transform_options, dict) and all(isinstance(k, str) for k in transform_options)
        ):
            raise ValueError(f"transform_options must be a dict of option names to values, got {transform_options!r}")
        deployment = dict(transform_options or {})
        used = False
        self.base_only = bool(base_only)
        directory = Path(agent)
        config = read_agent_config(directory)
        self.config = config
        env_kwargs = dict(config.get("env_kwargs") or {})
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
        #: The action transform: a :class:`Residual`, a :class:`BoundedFeedback`, or the
        #: ``controller_transform`` of a wrapper that has one (e.g. the MPC residual of ``rl-mpc``,
        #: which is stateful: it has ``reset``).
        self.residual: Any = None
        self.rescale: tuple[float, float] | None = None
        for name, kwargs in wrapper_specs(config.get("env_wrapper")):
            short = name.rpartition(".")[2]
            if name in TRAINING_ONLY_WRAPPERS:
                continue
            if short == "ResidualFeedForward":
                self.residual = Residual(params, observation_structure, **kwargs)
            elif short == "BoundedResidualFeedback":
                self.residual = BoundedFeedback(params, observation_structure, **kwargs)
            elif short == "TrackingErrorObservation":
                self.features = TrackingFeatures(observation_structure, agent_period, **kwargs)
            elif short == "RescaleAction":
                self.rescale = (float(kwargs.get("min_action", -1.0)), float(kwargs.get("max_action", 1.0)))
            else:
                transform = getattr(_wrapper_class(name), "controller_transform", None)
                if not callable(transform):
                    raise ValueError(f"RLController cannot reproduce the training wrapper {name!r}")
                try:
                    self.residual = transform(params, observation_structure, **{**kwargs, **deployment})
                except TypeError as exc:  # an option the transform does not take
                    if not deployment:
                        raise
                    raise ValueError(f"transform_options {sorted(deployment)} do not fit {name!r}: {exc}") from exc
                used = True
        if deployment and not used:
            raise ValueError(
                f"transform_options {sorted(deployment)} need an agent whose training wrapper has a "
                f"controller_transform; {str(directory)!r} has none"
            )
        # an agent whose transform needs the reference's preview (an MPC base) was trained with it;
        # any other transform reads none, so a preview in training means an observation we cannot rebuild
        if not hasattr(self.residual, "env_requirements"):
            for key in ("preview_steps", "preview_stride"):
                if int(env_kwargs.get(key, 0 if key == "preview_steps" else 1)) != (0 if key == "preview_steps" else 1):
                    raise ValueError(f"the agent was trained with {key}={env_kwargs[key]}; RLController supports none")
        if self.base_only and self.residual is None:
            raise ValueError("base_only needs an agent trained with a residual wrapper (it has no base law)")

        try:
            import stable_baselines3  # noqa: F401
        except ImportError as exc:
            raise ImportError(
                f"the RL controller needs Stable-Baselines3 and torch: pip install 'cspr-gym[rl]' ({exc})"
            ) from exc

        algo = agent_algo(config, directory / "config.yml")
        model_path = directory / "model.zip"
        if not model_path.is_file():
            raise ValueError(f"agent directory {str(directory)!r} has no model.zip")
        self.model = load_model(algo, model_path, device="cpu")
        self.normalizer: Any = None
        stats = directory / "vecnormalize.pkl"
        if config.get("normalize"):
            if not stats.is_file():
                raise ValueError(f"agent directory {str(directory)!r} has no vecnormalize.pkl")
            # SB3's VecNormalize, without its env
            self.normalizer = load_normalizer(stats, observation_space=self.model.observation_space)
        self._count = 0
        self._torque = np.zeros(3)
        self._action = np.zeros(int(getattr(self.residual, "action_size", 3)))

    def reset(self) -> None:
        """Start an episode: zero the integral, decide at the next call."""
        super().reset()
        self._count = 0
        if self.features is not None:
            self.features.reset()
        if callable(getattr(self.residual, "reset", None)):
            self.residual.reset()  # a stateful base controller (the MPC of rl-mpc)

    def clone(self) -> RLController:
        """A twin sharing the (read-only) network and statistics, with its own episode state."""
        import copy

        twin = copy.copy(self)
        twin._batch = []
        twin.features = copy.deepcopy(self.features)
        if callable(getattr(self.residual, "reset", None)):
            twin.residual = copy.deepcopy(self.residual)
        twin.compute_times = []
        twin.reset()
        return twin

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m): a new decision every ``hold`` calls, held in between. A transform
        that acts every control period (the MPC residual, ``steps`` > 1 or not) holds the *action*
        for its ``hold`` periods and computes the torques at every call, as its training wrapper."""
        raw = np.zeros(self.observation_size)
        for name, sl in self.observation_structure.items():
            raw[sl] = obs[name]
        every = getattr(self.residual, "hold", None)
        if every is not None:
            if self._count % int(every) == 0:
                self._action = self.decide(raw)
            self._count += 1
            base, correction = self.residual.torques(raw, self._action)
            return np.asarray(base + correction, dtype=np.float64)
        if self._count % self.hold == 0:
            self._torque = self.torques(raw)
        self._count += 1
        return self._torque.copy()

    def decide(self, raw: FloatArray) -> FloatArray:
        """The agent's action for a raw flat observation: features, normalization, the policy's mean
        (advances the features' integral by one agent period)."""
        x = self.features(raw) if self.features is not None else raw.astype(np.float32)
        if self.normalizer is not None:
            x = self.normalizer.normalize_obs(x[None])[0]
        if self.base_only:
            return np.zeros(int(getattr(self.residual, "action_size", 3)))
        action, _ = self.model.predict(x.astype(np.float32), deterministic=True)
        return np.asarray(action, dtype=np.float64).reshape(-1)

    def torques(self, raw: FloatArray) -> FloatArray:
        """One decision of the agent for a raw flat observation (N·m)."""
        a = self.decide(raw)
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
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cspr_gym.scenarios import scenario_env_kwargs
    from cspr_gym.training_paths import evaluation_wrappers
    from cspr_gym.wrappers import apply_wrappers

    directory = Path(agent)
    config = read_agent_config(directory)
    algo = agent_algo(config, directory / "config.yml")
    world = scenario if scenario is not None else config.get("scenario") or "nominal"
    kwargs = {**scenario_env_kwargs(world), **dict(config.get("env_kwargs") or {}), **env_kwargs}
    wrappers = evaluation_wrappers(config.get("env_wrapper"))  # the paths are the caller's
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
        venv = load_normalizer(stats, venv)
        venv.training = False
        venv.norm_reward = False
    model_path = directory / "model.zip"
    if not model_path.is_file():
        raise ValueError(f"agent directory {str(directory)!r} has no model.zip")
    return load_model(algo, model_path, env=venv, device="cpu"), venv


def agent_env_requirements(agent: str | Path) -> dict[str, Any]:
    """Env options an agent folder's controller needs beyond the scenario's: the reference preview
    it was trained with (an MPC base reads it), at ``frame_skip=1``; none for the other agents."""
    kwargs = dict(read_agent_config(agent).get("env_kwargs") or {})
    steps = int(kwargs.get("preview_steps", 0))
    if steps == 0:
        return {}
    return {"preview_steps": steps, "preview_stride": int(kwargs.get("preview_stride", 1)), "frame_skip": 1}


def _wrapper_class(name: str) -> Any:
    """The class of a training wrapper named ``module.Class`` in an agent's ``config.yml``."""
    import importlib

    module_name, _, class_name = name.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"RLController cannot import the training wrapper {name!r} ({_one_line(exc)})") from exc


# --- agent folders: each file read with an error that names it ------------------------------------

#: Where SB3 keeps each algorithm's policies (the ``__module__`` saved in ``model.zip``'s ``data``).
_POLICY_MODULES = {"sac": "stable_baselines3.sac.", "td3": "stable_baselines3.td3.", "ppo": "stable_baselines3.common."}
#: Policies of our own (``cspr_gym.baselines.residual.ZeroMeanPolicy``), subclasses of SB3's.
_OWN_POLICIES = "cspr_gym."


def _one_line(exc: BaseException, limit: int = 200) -> str:
    """An exception as ``Type: message`` on one line, cut at ``limit`` characters."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_agent_config(directory: str | Path) -> dict[str, Any]:
    """The ``config.yml`` of an agent folder as a mapping; ValueError naming the file otherwise."""
    path = Path(directory) / "config.yml"
    if not path.is_file():
        raise ValueError(f"agent directory {str(directory)!r} has no config.yml (written by cspr train)")
    try:
        config = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ValueError(f"{str(path)!r} is not valid YAML ({_one_line(exc)})") from exc
    if not isinstance(config, dict):
        raise ValueError(f"{str(path)!r} must be a mapping (as cspr train writes it), got a {type(config).__name__}")
    for key in ("args", "env_kwargs"):
        if not isinstance(config.get(key) or {}, dict):
            raise ValueError(f"{str(path)!r}: {key} must be a mapping, got {config[key]!r}")
    return config


def agent_algo(config: dict[str, Any], config_path: str | Path) -> str:
    """The algorithm a ``config.yml`` names (``args.algo``), checked against the ones we load."""
    algo = str((config.get("args") or {}).get("algo", "sac"))
    if algo not in _POLICY_MODULES:
        raise ValueError(f"{str(config_path)!r}: algo must be one of {sorted(_POLICY_MODULES)}, got {algo!r}")
    return algo


def load_model(algo: str, path: str | Path, **kwargs: Any) -> Any:
    """``SB3_ALGO.load(path, **kwargs)`` with a ValueError naming the file if it is not a model of ``algo``
    (not a zip, a truncated ``policy.pth`` inside it, a policy of another algorithm)."""
    import json
    import zipfile

    from stable_baselines3 import PPO, SAC, TD3

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            saved = json.loads(archive.read("data")).get("policy_class", {}).get("__module__", "")
    except (zipfile.BadZipFile, KeyError, ValueError, AttributeError) as exc:
        raise ValueError(f"{str(path)!r} is not a Stable-Baselines3 model archive ({_one_line(exc)})") from exc
    if saved and not str(saved).startswith((_POLICY_MODULES[algo], _OWN_POLICIES)):
        holds = next((name for name, prefix in _POLICY_MODULES.items() if str(saved).startswith(prefix)), saved)
        raise ValueError(f"{str(path)!r} holds a {holds} policy ({saved}), but the agent's algo is {algo!r}")
    algos: dict[str, Any] = {"sac": SAC, "td3": TD3, "ppo": PPO}
    try:
        return algos[algo].load(str(path), **kwargs)
    except Exception as exc:
        raise ValueError(f"cannot load {str(path)!r} as a {algo} model ({_one_line(exc)})") from exc


def load_normalizer(path: str | Path, venv: Any = None, observation_space: Any = None) -> Any:
    """SB3 ``VecNormalize`` statistics from ``path``, around ``venv`` if given; ValueError naming the
    file if it is truncated, not a ``VecNormalize``, or made for other observations than ``venv``'s
    or ``observation_space``'s."""
    from stable_baselines3.common.vec_env import VecNormalize

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"VecNormalize statistics {str(path)!r} do not exist")
    try:
        with path.open("rb") as fh:
            stats = pickle.load(fh)
    except Exception as exc:  # truncated, foreign, or from a library that is not installed
        raise ValueError(f"{str(path)!r} is not VecNormalize statistics ({_one_line(exc)})") from exc
    if not isinstance(stats, VecNormalize):
        raise ValueError(f"{str(path)!r} holds a {type(stats).__name__}, expected SB3's VecNormalize statistics")
    space = venv.observation_space if venv is not None else observation_space
    if space is not None and stats.observation_space.shape != space.shape:
        raise ValueError(
            f"{str(path)!r} normalizes observations of shape {stats.observation_space.shape}, "
            f"but the agent's observations have shape {space.shape}"
        )
    if venv is not None:
        stats.set_venv(venv)
    return stats
