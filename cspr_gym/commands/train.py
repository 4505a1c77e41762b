"""``cspr train``: train a PPO agent on CSPR-v0, read top to bottom.

    cspr train --seed 0 --scenario randomized --out runs/ppo-seed0

1. Arguments: one dataclass, :class:`Args` (field docstrings are the ``--help``).
2. Hyperparameters: rl-zoo's YAML layout keyed by env id (``train/hyperparams/<algo>.yml``), so
   ``python -m rl_zoo3.train --algo ppo --env CSPR-v0 --gym-packages cspr_gym --conf-file
   train/hyperparams/ppo.yml`` trains with the same files. ``env_kwargs`` go to ``gym.make``,
   ``env_wrapper`` lists the wrappers of :mod:`cspr_gym.wrappers`, ``normalize`` configures
   ``VecNormalize``; every other key is an argument of the algorithm. A *staged* file lists
   ordinary files instead (``CSPR-v0: {stages: [{hyperparams: FILE, timesteps: N}, ...]}``): one
   command trains them in sequence, each resumed from the previous stage's model at its last step
   (:func:`train_stages`).
3. Envs: seeded random reference paths (``reference="random"``, or the training distribution of
   :mod:`cspr_gym.training_paths` when the wrappers start with ``TrainingPaths``), the scenario's
   world (``--scenario``), Monitor, the wrappers, ``VecNormalize``. The evaluation env, which
   picks the best model, runs its own selection set: paths of the training distribution drawn
   with seeds ``eval_seed + k`` (``--eval-paths training``), or held-out random splines
   ``random-<eval_seed + k>`` (``--eval-paths random``); never the paper's four, never a
   leaderboard path.
4. Callbacks: EvalCallback keeping the best model (with its VecNormalize statistics), periodic
   checkpoints (model + VecNormalize), SB3's progress bar; TensorBoard logs in ``<out>/tb``.
5. Provenance beside the model: ``config.yml`` (resolved), ``command.txt``, ``versions.json``
   (packages, git commit), ``training.json`` (agent steps, wall and CPU time), and
   ``learning_curve.png`` (Monitor and evaluation logs).

Only PPO is offered: SAC and TD3 ran through the same pipeline but never reached a working agent
(docs/rl.md says what was measured), so they are not in the CLI.
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import importlib.resources
import inspect
import itertools
import json
import os
import shlex
import sys
import time
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from cspr_gym import ENV_ID
from cspr_gym.commands._output import output_folder, seed_argument
from cspr_gym.commands.provenance import git_commit, package_versions
from cspr_gym.scenarios import scenario_env_kwargs
from cspr_gym.training_paths import evaluation_wrappers

ALGOS = ("ppo",)
#: Selection sets of the evaluation callback: `--eval-paths`.
EVAL_PATHS = ("training", "random")
#: What the evaluation callback's return sums: `--eval-reward`.
EVAL_REWARDS = ("env", "shaped")
#: Kinds of training VecEnv: `--vec-env`.
VEC_ENVS = ("dummy", "native")
#: The shipped hyperparameter files (the repository's ``train/hyperparams``, installed as ``cspr_gym.train``).
HYPERPARAMS_DIR = Path(str(importlib.resources.files("cspr_gym.train"))) / "hyperparams"
#: Keys of the YAML that configure the pipeline rather than the algorithm (rl-zoo's meaning).
PIPELINE_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "env_kwargs", "noise_type", "noise_std")
#: The held-out evaluation paths are ``random-<eval_seed + k>``; training draws its own seeds.
DEFAULT_EVAL_SEED = 1_000_000


@dataclass
class Args:
    """Train a PPO agent on CSPR-v0 (training paths; the best model picked on a selection set of its own)."""

    algo: str = "ppo"
    """algorithm: ppo (SAC and TD3 never reached a working agent; see docs/rl.md)"""
    seed: int = 0
    """seed of everything: torch, numpy, the envs' random paths and randomized robots"""
    total_timesteps: int | None = None
    """agent steps to train (default: n_timesteps of the hyperparameter file)"""
    hyperparams: str | None = None
    """rl-zoo-style YAML file keyed by env id, or a staged file of such files run in sequence
    (default: train/hyperparams/<algo>.yml)"""
    out: str | None = None
    """output directory (default: runs/<algo>-<scenario>-seed<seed>)"""
    scenario: str = "nominal"
    """named scenario of the training world (nominal, realistic, randomized, randomized-dynamics;
    see cspr_gym.scenarios)"""
    resume: str | None = None
    """continue training from this model .zip (its VecNormalize .pkl is looked up beside it)"""
    n_envs: int | None = None
    """number of training envs (default: n_envs of the hyperparameter file)"""
    vec_env: str = "dummy"
    """training envs: dummy (SB3's DummyVecEnv of single envs, as rl-zoo) or native (one batched
    simulation, cspr_gym.envs.sb3.CSPRVecEnv with cspr_gym.vec_wrappers; the same episodes)"""
    eval_freq: int = 20_000
    """evaluate every this many agent steps (summed over the training envs)"""
    eval_episodes: int = 10
    """selection paths per evaluation"""
    eval_seed: int = DEFAULT_EVAL_SEED
    """first seed of the selection paths (path k drawn with seed eval_seed + k)"""
    eval_reward: str = "env"
    """what the selection return sums: env (the env's reward, as Monitor records it) or shaped (the
    reward of the YAML's wrapper chain, the one the agent trains on; its training-only bonus included)"""
    eval_paths: str = "training"
    """selection paths: training (the training distribution, cspr_gym.training_paths.validation_paths)
    or random (held-out random splines random-<eval_seed + k>, as the ppo-residual agent was selected)"""
    checkpoint_freq: int = 100_000
    """save a checkpoint every this many agent steps"""
    progress_bar: bool = True
    """show SB3's progress bar"""
    threads: int = 1
    """torch CPU threads (1 is fastest for small networks and deterministic)"""
    device: str = "cpu"
    """torch device"""


# --- arguments ------------------------------------------------------------------------------


def _field_docs(cls: type) -> dict[str, str]:
    """The string literal after each field of a dataclass (CleanRL/tyro-style help)."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in itertools.pairwise(body):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
        ):
            docs[prev.target.id] = str(node.value.value)
    return docs


#: Fields of :class:`Args` whose value is one of a fixed set.
CHOICES: dict[str, tuple[str, ...]] = {
    "algo": ALGOS,
    "vec_env": VEC_ENVS,
    "eval_paths": EVAL_PATHS,
    "eval_reward": EVAL_REWARDS,
}


def _value_type(annotation: Any) -> type:
    """The type a flag's text converts to: the field's type, ``X`` for ``X | None``."""
    union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
    kinds = [a for a in typing.get_args(annotation) if a is not type(None)] if union else [annotation]
    if len(kinds) != 1 or kinds[0] not in (bool, int, float, str):
        raise TypeError(f"Args field of type {annotation!r} has no command-line form")
    return kinds[0]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per field of :class:`Args`, typed by its annotation, its docstring as help."""
    docs = _field_docs(Args)
    hints = typing.get_type_hints(Args)
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        doc = docs.get(f.name, "")
        help_text = doc if "default" in doc else f"{doc} (default: {default})"
        kind = _value_type(hints[f.name])
        if kind is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        elif f.name in CHOICES:
            parser.add_argument(flag, choices=CHOICES[f.name], default=default, help=help_text)
        else:
            parser.add_argument(flag, type=kind, default=default, help=help_text)


def args_from_namespace(ns: argparse.Namespace) -> Args:
    """The :class:`Args` of a parsed namespace, validated."""
    args = Args(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(Args)})
    if args.algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {args.algo!r}")
    if args.vec_env not in VEC_ENVS:
        raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {args.vec_env!r}")
    if args.eval_paths not in EVAL_PATHS:
        raise ValueError(f"eval_paths must be one of {EVAL_PATHS}, got {args.eval_paths!r}")
    if args.eval_reward not in EVAL_REWARDS:
        raise ValueError(f"eval_reward must be one of {EVAL_REWARDS}, got {args.eval_reward!r}")
    for name in ("eval_freq", "eval_episodes", "checkpoint_freq", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(args, name)}")
    for name in ("seed", "eval_seed"):
        if getattr(args, name) < 0:
            raise ValueError(
                f"--{name.replace('_', '-')} must be a non-negative integer seed, got {getattr(args, name)}"
            )
    for name in ("total_timesteps", "n_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    return args


# --- hyperparameters and env -----------------------------------------------------------------


def load_hyperparams(path: str | Path) -> dict[str, Any]:
    """The ``CSPR-v0`` entry of an rl-zoo-style YAML file."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"hyperparameter file {str(p)!r} does not exist")
    with p.open() as fh:
        data = yaml.safe_load(fh)
    if not isinstance(data, dict) or ENV_ID not in data:
        raise ValueError(f"hyperparameter file {str(p)!r} has no entry {ENV_ID!r} (rl-zoo layout: keyed by env id)")
    return dict(data[ENV_ID])


def _normalize_kwargs(hp: dict[str, Any]) -> dict[str, Any] | None:
    spec = hp.get("normalize", False)
    if isinstance(spec, str):
        spec = ast.literal_eval(spec) if spec.strip().startswith("{") else spec.lower() == "true"
    if spec is False or spec is None:
        return None
    kwargs = {"norm_obs": True, "norm_reward": True} if spec is True else dict(spec)
    if "gamma" in hp:
        kwargs.setdefault("gamma", hp["gamma"])
    return kwargs


def _algo_kwargs(hp: dict[str, Any]) -> dict[str, Any]:
    """The algorithm's constructor arguments: rl-zoo's strings turned into objects."""
    import torch
    from stable_baselines3.common.utils import LinearSchedule

    kwargs = {k: v for k, v in hp.items() if k not in PIPELINE_KEYS}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"dict": dict, "nn": torch.nn})  # rl-zoo's format
    for key in ("learning_rate", "clip_range"):
        value = kwargs.get(key)
        if isinstance(value, str) and value.startswith("lin_"):
            kwargs[key] = LinearSchedule(float(value[4:]), 0.0, 1.0)
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    return kwargs


def _policy(name: Any) -> Any:
    """SB3's policy name (``MlpPolicy``) or a policy class named ``package.module:Class``."""
    if not (isinstance(name, str) and ":" in name):
        return name
    import importlib

    module_name, _, class_name = name.partition(":")
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"cannot import the policy {name!r}: {exc}") from exc


def make_envs(
    env_kwargs: dict[str, Any],
    wrappers: object,
    n_envs: int,
    seed: int,
    monitor_dir: str | None,
    references: list[Any] | None,
    vec_env: str = "dummy",
    monitored: bool = True,
) -> Any:
    """A ``DummyVecEnv`` of ``n_envs`` CSPR-v0 envs: Monitor then the ``env_wrapper`` chain
    (SB3's and rl-zoo's order), optionally cycling through fixed ``references`` (episode k
    seeded ``seed + k``, so the scenario's random draws repeat at every evaluation).

    ``vec_env="native"``: the same robots as one batched simulation (``CSPRVecEnv``), then
    ``VecMonitor`` and the ``VecEnv`` forms of the wrappers (:mod:`cspr_gym.vec_wrappers`);
    robot i is seeded ``seed + i`` as env i of the ``DummyVecEnv`` (not with ``references``).
    ``monitored=False``: no Monitor (an evaluation env whose return is the wrapper chain's reward).
    """
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    import cspr_gym  # noqa: F401  (registers CSPR-v0)
    from cspr_gym.wrappers import FixedReferences, apply_wrappers

    if vec_env == "native":
        from cspr_gym.envs import CSPRVectorEnv
        from cspr_gym.envs.sb3 import CSPRVecEnv
        from cspr_gym.vec_wrappers import apply_vec_wrappers, info_keys, wrap_vector_env

        if references:
            raise ValueError("fixed references need single envs: use vec_env='dummy'")
        if monitor_dir is not None:
            os.makedirs(monitor_dir, exist_ok=True)
        # float64 rewards, cast after the wrappers; of the per-step info entries only those the wrappers read
        base = wrap_vector_env(CSPRVectorEnv(n_envs, **env_kwargs), wrappers)
        native = CSPRVecEnv(base, info_keys=info_keys(wrappers), reward_dtype=np.float64)
        native.seed(seed)
        monitor = os.path.join(monitor_dir, "native") if monitor_dir is not None else None
        return apply_vec_wrappers(VecMonitor(native, filename=monitor), wrappers)
    if vec_env != "dummy":
        raise ValueError(f"vec_env must be one of {VEC_ENVS}, got {vec_env!r}")

    def wrap(env: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
        return apply_wrappers(env, wrappers)

    def make(**kwargs: Any) -> gym.Env[Any, Any]:
        env = gym.make(ENV_ID, **kwargs)
        return FixedReferences(env, references, [seed + k for k in range(len(references))]) if references else env

    if not monitored:  # SB3's evaluate_policy then sums the rewards of the wrapper chain, not Monitor's
        unmonitored = DummyVecEnv([lambda: wrap(make(**env_kwargs)) for _ in range(n_envs)])
        unmonitored.seed(seed)
        return unmonitored
    return make_vec_env(
        make,
        n_envs=n_envs,
        seed=seed,
        env_kwargs=env_kwargs,
        monitor_dir=monitor_dir,
        wrapper_class=wrap,
        vec_env_cls=DummyVecEnv,
    )


# --- provenance -------------------------------------------------------------------------------


def read_monitor(directory: Path) -> NDArray[np.float64]:
    """Episodes of SB3's ``*.monitor.csv`` files as rows (return, length, wall time), by time."""
    rows: list[tuple[float, float, float]] = []
    for path in sorted(directory.glob("*.monitor.csv")):
        with path.open() as fh:
            fh.readline()  # the JSON header line
            rows += [(float(r["r"]), float(r["l"]), float(r["t"])) for r in csv.DictReader(fh)]
    arr = np.array(rows, dtype=float).reshape(-1, 3)
    return arr[np.argsort(arr[:, 2], kind="stable")]


def plot_learning_curve(out: Path, title: str) -> Path:
    """``learning_curve.png``: training episode return (Monitor) and held-out evaluation return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    episodes = read_monitor(out / "monitor")
    if len(episodes):
        steps = np.cumsum(episodes[:, 1])
        ret = episodes[:, 0] / np.maximum(episodes[:, 1], 1)
        window = max(len(ret) // 50, 1)
        smooth = np.convolve(ret, np.ones(window) / window, mode="valid")
        ax.plot(steps[window - 1 :], smooth, label=f"training paths (mean over {window} episodes)")
    evals = out / "evaluations.npz"
    if evals.is_file():
        data = np.load(evals)
        per_step = data["results"] / np.maximum(data["ep_lengths"], 1)
        ax.errorbar(
            data["timesteps"],
            per_step.mean(axis=1),
            yerr=per_step.std(axis=1),
            fmt="o-",
            label="selection paths (the evaluation callback)",
        )
    ax.set_xlabel("agent steps")
    ax.set_ylabel("env reward per step (without bonus)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    fig.tight_layout()
    path = out / "learning_curve.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- training -----------------------------------------------------------------------------------


def vecnormalize_beside(model_path: Path) -> Path | None:
    """The VecNormalize statistics saved with a model: ``vecnormalize.pkl`` beside ``best_model.zip``
    or a checkpoint's ``<prefix>_vecnormalize_<n>_steps.pkl``."""
    name = model_path.name
    candidates = [model_path.parent / "vecnormalize.pkl"]
    if name.endswith("_steps.zip"):
        prefix, _, rest = name.rpartition("_")[0].rpartition("_")
        candidates.insert(0, model_path.parent / f"{prefix}_vecnormalize_{rest}_steps.pkl")
    return next((c for c in candidates if c.is_file()), None)


def selection_paths(args: Args, scenario_kwargs: dict[str, Any], wrappers: object = None) -> list[Any]:
    """The evaluation callback's paths: ``validation_paths(eval_seed, eval_episodes)`` of the
    training distribution (with the family weights of the ``env_wrapper`` chain's
    ``TrainingPaths`` where it gives a family the default leaves out, e.g. ``top``), or the
    names ``random-<eval_seed + k>`` (``--eval-paths random``)."""
    from cspr_gym.training_paths import validation_paths

    if args.eval_paths == "random":
        return [f"random-{args.eval_seed + k}" for k in range(args.eval_episodes)]
    nominal = scenario_kwargs.get("nominal_params") or scenario_kwargs.get("params")
    return list(validation_paths(args.eval_seed, args.eval_episodes, nominal, path_config_of(wrappers)))


def path_config_of(wrappers: object) -> Any:
    """The :class:`~cspr_gym.training_paths.TrainingPathConfig` of selection and test paths for an
    ``env_wrapper`` chain: its ``TrainingPaths`` weights if they draw the ``top`` family, else the
    default one (so the earlier agents' selection and test sets stay what they were)."""
    from cspr_gym.training_paths import PATH_WRAPPERS, TrainingPathConfig, _path_config
    from cspr_gym.wrappers import wrapper_specs

    for name, kwargs in wrapper_specs(wrappers):
        if name in PATH_WRAPPERS and float(kwargs.get("top", 0.0)) > 0.0:
            return _path_config(kwargs)
    return TrainingPathConfig()


def train(args: Args, command: str, stage_end: bool = False) -> Path:
    """Train one agent; returns the output directory. A hyperparameter file with ``stages`` runs
    them in sequence (:func:`train_stages`). ``stage_end``: also save the model and its
    VecNormalize statistics at the first step that reaches the run's total, as a checkpoint
    (``checkpoints/rl_model_<n>_steps.zip``), the start of a next stage."""
    hp_file = Path(args.hyperparams) if args.hyperparams else HYPERPARAMS_DIR / f"{args.algo}.yml"
    hp = load_hyperparams(hp_file)
    if "stages" in hp:
        return train_stages(args, hp_file, command)
    return _train_one(args, command, hp_file, hp, stage_end)


def _train_one(args: Args, command: str, hp_file: Path, hp: dict[str, Any], stage_end: bool) -> Path:
    """One training run of one hyperparameter file (:func:`train`)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    from cspr_gym.baselines.rl import load_model, load_normalizer

    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    set_random_seed(args.seed)

    total = int(args.total_timesteps or float(hp.get("n_timesteps", 100_000)))
    n_envs = int(args.n_envs or hp.get("n_envs", 1))
    env_kwargs = {"reference": "random", **dict(hp.get("env_kwargs") or {})}
    if env_kwargs["reference"] != "random":
        raise ValueError(
            f"training must use reference='random' (never the paper's paths), got {env_kwargs['reference']!r}"
        )
    scenario_kwargs = scenario_env_kwargs(args.scenario)
    env_kwargs = {**env_kwargs, **scenario_kwargs}
    wrappers = hp.get("env_wrapper")
    eval_references = selection_paths(args, scenario_kwargs, wrappers)
    normalize = _normalize_kwargs(hp)
    out = output_folder(args.out or f"runs/{args.algo}-{args.scenario}-seed{args.seed}", "--out")
    out.mkdir(parents=True, exist_ok=True)

    # provenance first, so that even an interrupted run says what it was
    config = {
        "env_id": ENV_ID,
        "args": dataclasses.asdict(args),
        "hyperparams_file": str(hp_file),
        "hyperparams": hp,
        "total_timesteps": total,
        "n_envs": n_envs,
        "scenario": args.scenario,
        "env_kwargs": {k: v for k, v in env_kwargs.items() if k not in scenario_kwargs},
        "eval_references": [r if isinstance(r, str) else r.name for r in eval_references],
        "env_wrapper": wrappers,
        "normalize": normalize,
    }
    (out / "config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    (out / "command.txt").write_text(command + "\n")
    (out / "versions.json").write_text(
        json.dumps({**package_versions(), "git_commit": git_commit(), "seed": args.seed}, indent=2) + "\n"
    )

    venv = make_envs(env_kwargs, wrappers, n_envs, args.seed, str(out / "monitor"), None, args.vec_env)
    eval_env = make_envs(
        env_kwargs,
        evaluation_wrappers(wrappers),
        1,
        args.eval_seed,
        None,
        eval_references,
        monitored=args.eval_reward == "env",
    )
    if args.resume:
        resume = Path(args.resume)
        if not resume.is_file():
            raise ValueError(f"resume model {str(resume)!r} does not exist")
        stats = vecnormalize_beside(resume)
        if normalize is not None:
            if stats is None:
                raise ValueError(f"no VecNormalize statistics beside {str(resume)!r}")
            venv = load_normalizer(stats, venv)
    elif normalize is not None:  # SB3's VecNormalize with its training step compiled: the same bytes
        from cspr_gym.vec_wrappers import CompiledVecNormalize

        venv = CompiledVecNormalize(venv, **normalize)
    if normalize is not None:
        eval_env = VecNormalize(eval_env, training=False, norm_obs=normalize.get("norm_obs", True), norm_reward=False)

    algo_cls: Any = {"ppo": PPO}[args.algo]
    kwargs = _algo_kwargs(hp)
    if args.resume:
        model = load_model(args.algo, args.resume, env=venv, device=args.device, tensorboard_log=str(out / "tb"))
    else:
        model = algo_cls(
            _policy(hp.get("policy", "MlpPolicy")),
            venv,
            seed=args.seed,
            device=args.device,
            tensorboard_log=str(out / "tb"),
            verbose=0,
            **kwargs,
        )

    class SaveVecNormalize(BaseCallback):
        """Save the VecNormalize statistics next to the new best model."""

        def _on_step(self) -> bool:
            vn = self.model.get_vec_normalize_env()
            if vn is not None:
                vn.save(str(out / "vecnormalize.pkl"))
            return True

    callbacks = [
        EvalCallback(
            eval_env,
            callback_on_new_best=SaveVecNormalize(),
            n_eval_episodes=args.eval_episodes,
            eval_freq=max(args.eval_freq // n_envs, 1),
            log_path=str(out),
            best_model_save_path=str(out),
            deterministic=True,
        ),
        CheckpointCallback(
            save_freq=max(args.checkpoint_freq // n_envs, 1),
            save_path=str(out / "checkpoints"),
            save_vecnormalize=True,
        ),
    ]
    end = stage_end_callback(total, out / "checkpoints") if stage_end else None
    if end is not None:
        callbacks.append(end)
    start_timesteps = int(model.num_timesteps) if args.resume else 0
    t0, cpu0 = time.time(), time.process_time()
    model.learn(
        total_timesteps=total,
        callback=callbacks,
        progress_bar=args.progress_bar,
        reset_num_timesteps=not args.resume,
        tb_log_name=args.algo,
    )
    wall, cpu = time.time() - t0, time.process_time() - cpu0
    model.save(str(out / "final_model"))
    if normalize is not None:
        vn = model.get_vec_normalize_env()
        assert vn is not None
        vn.save(str(out / "final_vecnormalize.pkl"))
    summary = {
        "start_timesteps": start_timesteps,
        "total_timesteps": int(model.num_timesteps),
        "wall_time_s": round(wall, 1),
        "cpu_time_s": round(cpu, 1),  # this process's CPU time: what the run costs on a shared machine
        "load_average_after": [round(x, 2) for x in os.getloadavg()],
        "threads": args.threads,
    }
    if end is not None:
        summary["stage_end_model"] = str(end.path)
    (out / "training.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_learning_curve(out, f"{args.algo.upper()} on {ENV_ID} ({args.scenario}), seed {args.seed}")
    print(f"trained {model.num_timesteps} steps in {wall:.0f} s wall, {cpu:.0f} s CPU; best model and logs in {out}")
    return out


def stage_end_callback(steps: int, directory: Path) -> Any:
    """A callback saving the model and its VecNormalize statistics at the first step at which the
    run has trained ``steps`` agent steps, as CheckpointCallback names them (mid-rollout: what a
    checkpoint at that step holds); its ``path`` is the model's file once saved."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _SaveAtTotal(BaseCallback):
        def __init__(self, steps: int, directory: Path) -> None:
            super().__init__()
            self.steps, self.directory, self.target = steps, directory, 0
            self.path: Path | None = None

        def _on_training_start(self) -> None:
            self.target = self.model.num_timesteps + self.steps  # a resumed run adds its steps

        def _on_step(self) -> bool:
            if self.path is None and self.model.num_timesteps >= self.target:
                self.directory.mkdir(parents=True, exist_ok=True)
                n = self.model.num_timesteps
                # CheckpointCallback's names, so that vecnormalize_beside finds the statistics
                self.path = self.directory / f"rl_model_{n}_steps.zip"
                self.model.save(str(self.path))
                vn = self.model.get_vec_normalize_env()
                if vn is not None:
                    vn.save(str(self.directory / f"rl_model_vecnormalize_{n}_steps.pkl"))
            return True

    return _SaveAtTotal(steps, directory)


#: Keys of one stage of a staged hyperparameter file.
STAGE_KEYS = ("hyperparams", "timesteps")


@dataclass(frozen=True)
class Stage:
    """One stage of a staged hyperparameter file: an ordinary hyperparameter file (a path relative
    to the staged file's folder) trained for ``timesteps`` agent steps (its ``--total-timesteps``)."""

    hyperparams: Path
    timesteps: int


def load_stages(path: str | Path) -> list[Stage]:
    """The stages of a staged hyperparameter file: ``CSPR-v0: {stages: [{hyperparams: FILE, timesteps: N}, ...]}``."""
    entry = load_hyperparams(path)
    if set(entry) != {"stages"}:
        raise ValueError(f"staged hyperparameter file {str(path)!r} must hold only 'stages', got keys {sorted(entry)}")
    stages = entry["stages"]
    if not isinstance(stages, list) or not stages:
        raise ValueError(f"{str(path)!r}: stages must be a non-empty list, got {stages!r}")
    result = []
    for k, stage in enumerate(stages, 1):
        if not isinstance(stage, dict) or set(stage) != set(STAGE_KEYS):
            raise ValueError(f"{str(path)!r}: stage {k} must have exactly the keys {list(STAGE_KEYS)}, got {stage!r}")
        steps = stage["timesteps"]
        if isinstance(steps, float) and steps.is_integer():
            steps = int(steps)
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
            raise ValueError(f"{str(path)!r}: stage {k} timesteps must be an integer >= 1, got {steps!r}")
        file = Path(path).parent / str(stage["hyperparams"])
        if "stages" in load_hyperparams(file):
            raise ValueError(f"{str(path)!r}: stage {k}'s file {str(file)!r} is itself staged")
        result.append(Stage(file, steps))
    return result


def train_stages(args: Args, hp_file: Path, command: str) -> Path:
    """Train the stages of a staged hyperparameter file in sequence, as ``cspr train`` runs would:
    stage k in ``<out>/stage<k>`` with the command's arguments, its file and steps, resumed from
    stage k-1's model at its last step (and its VecNormalize statistics). The last stage's best
    model is the run's: ``<out>`` gets its ``best_model.zip``, ``vecnormalize.pkl``, ``config.yml``
    (with the stages), ``evaluations.npz`` and ``learning_curve.png``, the earlier stages' as
    ``evaluations_stage<k>.npz`` and ``learning_curve_stage<k>.png``, and a ``training.json`` summing them."""
    import shutil

    if args.total_timesteps is not None or args.resume is not None:
        raise ValueError(
            f"{str(hp_file)!r} is staged (each stage sets its steps and starts from the previous one): "
            "--total-timesteps and --resume do not apply"
        )
    stages = load_stages(hp_file)
    out = output_folder(args.out or f"runs/{args.algo}-{args.scenario}-seed{args.seed}", "--out")
    out.mkdir(parents=True, exist_ok=True)
    resume: str | None = None
    summaries, runs = [], []
    for k, stage in enumerate(stages, 1):
        stage_args = dataclasses.replace(
            args,
            hyperparams=str(stage.hyperparams),
            total_timesteps=stage.timesteps,
            resume=resume,
            out=str(out / f"stage{k}"),
        )
        run = _train_one(
            stage_args,
            f"{command}\n# stage {k}: {_cmd(stage_args)}",
            stage.hyperparams,
            load_hyperparams(stage.hyperparams),
            stage_end=k < len(stages),
        )
        runs.append(run)
        summary = json.loads((run / "training.json").read_text())
        summaries.append({"hyperparams": str(stage.hyperparams), "timesteps": stage.timesteps, **summary})
        if k < len(stages):
            resume = summary["stage_end_model"]
    last = runs[-1]
    for name in ("best_model.zip", "vecnormalize.pkl", "evaluations.npz", "learning_curve.png"):
        if (last / name).is_file():
            shutil.copyfile(last / name, out / name)
    for k, run in enumerate(runs[:-1], 1):
        for name, suffix in (("evaluations", ".npz"), ("learning_curve", ".png")):
            if (run / f"{name}{suffix}").is_file():
                shutil.copyfile(run / f"{name}{suffix}", out / f"{name}_stage{k}{suffix}")
    config = yaml.safe_load((last / "config.yml").read_text())
    config["stages"] = [{"hyperparams": str(s.hyperparams), "timesteps": s.timesteps} for s in stages]
    config["staged_hyperparams_file"] = str(hp_file)
    (out / "config.yml").write_text(yaml.safe_dump(config, sort_keys=False))
    (out / "command.txt").write_text((last / "command.txt").read_text())
    shutil.copyfile(last / "versions.json", out / "versions.json")
    total = {
        "total_timesteps": summaries[-1]["total_timesteps"],
        "wall_time_s": round(sum(s["wall_time_s"] for s in summaries), 1),
        "cpu_time_s": round(sum(s["cpu_time_s"] for s in summaries), 1),
        "load_average_after": summaries[-1]["load_average_after"],
        "threads": args.threads,
        "stages": summaries,
    }
    (out / "training.json").write_text(json.dumps(total, indent=2) + "\n")
    return out


# --- the shipped agent ---------------------------------------------------------------------------

#: Files of a run copied into an agent directory (``model.zip`` is the best model).
AGENT_FILES = (
    "config.yml",
    "command.txt",
    "versions.json",
    "training.json",
    "learning_curve.png",
    "evaluations.npz",
)
REPORT_SCENARIOS = ("nominal", "realistic")


def export_agent(run_dir: str | Path, agent_dir: str | Path) -> Path:
    """Copy a run's best model, its VecNormalize statistics and its provenance into ``agent_dir``."""
    import shutil

    run, agent = Path(run_dir), Path(agent_dir)
    best = run / "best_model.zip"
    if not best.is_file():
        raise ValueError(f"run directory {str(run)!r} has no best_model.zip (written by cspr train)")
    agent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(best, agent / "model.zip")
    if (run / "vecnormalize.pkl").is_file():
        shutil.copyfile(run / "vecnormalize.pkl", agent / "vecnormalize.pkl")
    for name in AGENT_FILES:
        if (run / name).is_file():
            shutil.copyfile(run / name, agent / name)
    for path in [*run.glob("evaluations_stage*.npz"), *run.glob("learning_curve_stage*.png")]:  # a staged run's
        shutil.copyfile(path, agent / path.name)
    return agent


def agent_report(
    agent_dir: str | Path, seed: int = 0, transform_options: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The agent (``rl``) and its base law alone (a zero action: ``feedforward`` for a residual on the
    feed-forward, ``bounded-pd`` for a residual on the bounded PD law) on the paper's four paths in
    ``nominal`` and ``realistic`` (``cspr_gym.baselines.evaluate``); written to ``<agent_dir>/metrics.json``.
    ``transform_options``: the action transform's options at deployment, for both (``RLController``'s)."""
    from cspr_gym.baselines.registry import evaluate
    from cspr_gym.baselines.rl import RLController, agent_env_requirements
    from cspr_gym.bounded_residual import BoundedFeedback
    from cspr_gym.references import PAPER_REFERENCES
    from cspr_gym.scenarios import make_env

    results: list[dict[str, Any]] = []
    for scenario in REPORT_SCENARIOS:
        kwargs = {**scenario_env_kwargs(scenario), **agent_env_requirements(agent_dir)}
        env = make_env(PAPER_REFERENCES[0], **kwargs)  # the agent sees the scenario's nominal robot, whatever the path
        nominal, structure = env.unwrapped.nominal_params, env.unwrapped.observation_structure  # type: ignore[attr-defined]
        env.close()
        agent = RLController(nominal, structure, agent_dir, transform_options=transform_options)
        base: Any = "feedforward"
        base_name = "feedforward"
        if isinstance(agent.residual, BoundedFeedback) or hasattr(agent.residual, "env_requirements"):
            base = RLController(nominal, structure, agent_dir, base_only=True, transform_options=transform_options)
            base_name = str(getattr(agent.residual, "base", "bounded-pd"))  # mpc-ff for rl-mpc
        for reference in PAPER_REFERENCES:
            for name, controller in (("rl", agent), (base_name, base)):
                episode, metrics = evaluate(controller, reference, seed=seed, **kwargs)
                results.append(
                    {
                        "controller": name,
                        "reference": reference,
                        "scenario": scenario,
                        "seed": seed,
                        "termination_reason": episode.termination_reason,
                        "metrics": metrics,
                    }
                )
    report: dict[str, Any] = {"agent": str(agent_dir), "results": results}
    if transform_options:
        report["transform_options"] = dict(transform_options)
    (Path(agent_dir) / "metrics.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def report_table(report: dict[str, Any]) -> str:
    """The report as a Markdown table (contour error RMS/max in mm, slack and out-of-bounds time in s)."""
    lines = [
        "| scenario | path | controller | contour RMS (mm) | contour max (mm) | time slack (s) "
        "| time outside bounds (s) | step overshoot (%) | step settling (s) | end |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["results"]:
        m = r["metrics"]
        overshoot, settling = m.get("overshoot_pct"), m.get("settling_time_s")
        lines.append(
            f"| {r['scenario']} | {r['reference']} | {r['controller']} | {1e3 * m['contour_error_rms_m']:.2f} | "
            f"{1e3 * m['contour_error_max_m']:.2f} | {m['time_slack_s']:.3f} | {m['time_outside_bounds_s']:.3f} | "
            f"{'–' if overshoot is None else f'{overshoot:.2f}'} | {'–' if settling is None else f'{settling:.3f}'} | "
            f"{r['termination_reason'] or 'path done'} |"
        )
    return "\n".join(lines)


# --- agents against each other on paths of the training distribution ------------------------------

#: Metrics of the test-path report, per episode.
COMPARISON_METRICS = ("contour_error_rms_m", "time_outside_bounds_s", "time_slack_s", "tension_min_n", "overshoot_pct")


def _comparison_controller(spec: str, transform_options: dict[str, Any] | None = None) -> tuple[str, Any]:
    """A controller of the test-path report: a registered name, an agent directory, or
    ``base:<agent directory>`` (the agent's residual transform with a zero action), an agent's
    with ``transform_options`` (``RLController``'s) if given."""
    from cspr_gym.baselines.registry import check_controller
    from cspr_gym.baselines.rl import RLController

    base = spec.startswith("base:")
    path = Path(spec.removeprefix("base:"))
    if (path / "config.yml").is_file():
        name = f"{path.name} (base law)" if base else path.name

        def factory(params: Any, structure: dict[str, slice]) -> Any:
            return RLController(params, structure, path, base_only=base, transform_options=transform_options)

        return name, factory
    if base:
        raise ValueError(f"base:{path} is not an agent directory (no config.yml)")
    check_controller(spec)
    return spec, spec


def compare_on_test_paths(
    controllers: list[str],
    count: int,
    scenario: str = "realistic",
    first_seed: int | None = None,
    wrappers: object = None,
    transform_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Each controller on ``count`` paths of the training distribution drawn with seeds
    ``first_seed + k`` (default :data:`cspr_gym.training_paths.TEST_SEED`), episode k seeded
    ``first_seed + k`` too; never trained or selected on (with the ``top`` family if the agent's
    ``env_wrapper`` chain ``wrappers`` draws it, :func:`path_config_of`). Rows: controller, path,
    family, metrics. ``transform_options`` go to the first controller, an agent directory, and to
    ``base:`` of it."""
    from cspr_gym.baselines.registry import evaluate
    from cspr_gym.baselines.rl import agent_env_requirements
    from cspr_gym.training_paths import TEST_SEED, validation_paths

    seed0 = TEST_SEED if first_seed is None else int(first_seed)
    kwargs = scenario_env_kwargs(scenario)
    paths = validation_paths(seed0, count, kwargs.get("nominal_params"), path_config_of(wrappers))
    rows: list[dict[str, Any]] = []
    for spec in controllers:
        own = spec.removeprefix("base:") == controllers[0]
        name, controller = _comparison_controller(spec, transform_options if own else None)
        folder = Path(spec.removeprefix("base:"))
        extra = agent_env_requirements(folder) if (folder / "config.yml").is_file() else {}
        for k, reference in enumerate(paths):
            episode, metrics = evaluate(controller, reference, seed=seed0 + k, **kwargs, **extra)
            rows.append(
                {
                    "controller": name,
                    "path": reference.name,
                    "family": reference.name.rpartition("-")[2],
                    "ended_early": episode.termination_reason is not None,
                    **{key: metrics.get(key) for key in COMPARISON_METRICS},
                }
            )
    report: dict[str, Any] = {"scenario": scenario, "first_seed": seed0, "count": count, "rows": rows}
    if transform_options:
        report["transform_options"] = dict(transform_options)
    return report


def comparison_table(report: dict[str, Any]) -> str:
    """Per controller and family: mean contour RMS (mm), summed plant time outside the bounds and
    slack time (s), episodes ended early."""
    rows = report["rows"]
    families = sorted({r["family"] for r in rows}) + ["all"]
    lines = [
        "| controller | family | paths | contour RMS (mm) | plant outside bounds (s) | slack (s) | ended early |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in dict.fromkeys(r["controller"] for r in rows):
        for fam in families:
            sub = [r for r in rows if r["controller"] == c and (fam == "all" or r["family"] == fam)]
            rms = [r["contour_error_rms_m"] for r in sub if r["contour_error_rms_m"] is not None]
            early = sum(r["ended_early"] for r in sub)
            score = f"{1e3 * float(np.mean(rms)):.2f}" if rms and not early else "–"
            outside = sum(r["time_outside_bounds_s"] or 0.0 for r in sub)
            slack = sum(r["time_slack_s"] or 0.0 for r in sub)
            lines.append(f"| {c} | {fam} | {len(sub)} | {score} | {outside:.3f} | {slack:.3f} | {early} |")
    return "\n".join(lines)


# --- cspr subcommands -----------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``train`` subcommand."""
    p = sub.add_parser("train", help="train a PPO agent on the training paths", description=Args.__doc__)
    add_arguments(p)
    p.set_defaults(func=run)
    q = sub.add_parser(
        "agent-report",
        help="export a trained run as an agent directory and measure it on the paper's paths",
        description="Copy <run>/best_model.zip and its provenance to --to (if given), then evaluate the agent and "
        "feed-forward alone on step, circle, lemniscate and line in nominal and realistic; writes metrics.json.",
    )
    q.add_argument("agent", help="agent directory (model.zip, vecnormalize.pkl, config.yml), or the run with --to")
    q.add_argument("--to", default=None, help="export the run directory AGENT into this agent directory first")
    q.add_argument("--seed", type=seed_argument, default=0, help="seed of the evaluation episodes, >= 0 (default: 0)")
    q.add_argument(
        "--test-paths",
        type=int,
        default=0,
        metavar="N",
        help="instead: the agent (and --compare) on N test paths of the training distribution (seeds "
        "2,000,000 + k, never trained or selected on), a table per family; writes test_paths.json",
    )
    q.add_argument(
        "--compare",
        nargs="*",
        default=["pid-antiwindup"],
        help="with --test-paths: other controllers (names, agent directories, or base:<agent directory> for an "
        "agent's base law with a zero action) (default: pid-antiwindup)",
    )
    q.add_argument("--scenario", default="realistic", help="with --test-paths: the scenario (default: realistic)")
    q.add_argument(
        "--transform-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an option of the agent's action transform at deployment (repeatable; a YAML value), as the "
        "registry gives it: e.g. fall_ratio=0.5 for baselines/agents/ppo-supervisor as rl-supervisor",
    )
    q.set_defaults(func=run_report)


def transform_options_argument(entries: list[str]) -> dict[str, Any]:
    """``--transform-option KEY=VALUE`` entries as a dict (each value read as YAML: numbers,
    booleans, strings); ValueError for an entry without ``=`` or with an empty key."""
    options: dict[str, Any] = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--transform-option must be KEY=VALUE, got {entry!r}")
        options[key.strip()] = yaml.safe_load(value)
    return options


def run_report(ns: argparse.Namespace) -> int:
    """Run ``cspr agent-report``."""
    if ns.to:
        output_folder(ns.to, "--to")
    options = transform_options_argument(ns.transform_option)
    agent = export_agent(ns.agent, ns.to) if ns.to else Path(ns.agent)
    if ns.test_paths:
        if ns.test_paths < 1:
            raise ValueError(f"--test-paths must be >= 1, got {ns.test_paths}")
        wrappers = (yaml.safe_load((agent / "config.yml").read_text()) or {}).get("env_wrapper")
        report = compare_on_test_paths(
            [str(agent), *ns.compare], ns.test_paths, ns.scenario, wrappers=wrappers, transform_options=options
        )
        (agent / "test_paths.json").write_text(json.dumps(report, indent=2) + "\n")
        print(comparison_table(report))
        print(f"wrote {agent / 'test_paths.json'}")
        return 0
    print(report_table(agent_report(agent, seed=ns.seed, transform_options=options)))
    print(f"wrote {agent / 'metrics.json'}")
    return 0


def run(ns: argparse.Namespace) -> int:
    """Run ``cspr train``."""
    args = args_from_namespace(ns)
    command = " ".join([Path(sys.argv[0]).name] + [shlex.quote(a) for a in sys.argv[1:]])
    train(args, f"{command}\n# resolved: {_cmd(args)}")
    return 0


def _cmd(args: Args) -> str:
    """The equivalent command line of ``args`` (when not called from the console)."""
    parts = ["cspr", "train"]
    for f in dataclasses.fields(Args):
        value = getattr(args, f.name)
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + flag[2:])
        elif value is not None:
            parts += [flag, shlex.quote(str(value))]
    return " ".join(parts)
