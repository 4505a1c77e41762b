"""Controller names → factories; ``make_controller`` is how evaluation and the leaderboard build them.

A name is either one of ``CONTROLLERS`` or ``package.module:ClassName`` for a user's own class,
constructed as ``ClassName(params, observation_structure)``. Add a controller in one place: here.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Callable
from typing import Any

from cspr_gym import evaluation
from cspr_gym.metrics import Episode
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference

from .base import PolicyPredictor
from .mpc import MPC

Factory = Callable[[RobotParams, dict[str, slice]], PolicyPredictor]


def _feedforward(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .feedforward import FeedForward

    return FeedForward(params, structure)


def _mpc(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .mpc import MPC

    return MPC(params, structure, solver="box3")  # the paper's controller, solved exactly


def _mpc_np80(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .mpc import MPC

    return MPC(params, structure, prediction_horizon=80, solver="box3")  # Table 1's R_Y = I_240 = I_{3·80}


def _mpc_preview(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .mpc import MPC

    return MPC(params, structure, preview=True, control_horizon=5, solver="daqp")


#: The MPCs with the guarantee raise R_ΔT as (s_0/s_z)^n where the cables flatten (s_z < s_0, the
#: mass above z ≈ -0.46 m on the centre line): the hold experiment of docs/controllers.md.
MPC_LIFT_SCHEDULE = (0.68, 4.0)


#: ρ of the fall limit of the controllers that promise the plant's bounds (``mpc-guarantee``, and
#: ``rl-supervisor`` at deployment): a commanded tension falls by at most half its excess over T_min
#: per control period, so the elastic cables' ringing stays above T_min (baselines/tension_rate.py;
#: the choice and its measurements in docs/controllers.md).
FALL_RATIO = 0.5


def _mpc_guarantee(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .mpc import MPC

    # the paper's MPC, Eq. 15 with the plant's motion, its tensions' fall limited (an input-rate bound)
    return MPC(params, structure, tension_guarantee=True, lift_schedule=MPC_LIFT_SCHEDULE, fall_ratio=FALL_RATIO)


#: ``mpc-ff``'s QP bounds lie this far inside [T_min, T_max] (N): the plant-tension guarantee's
#: drift within one control period.
MPC_FF_TENSION_MARGIN = 0.01
#: ... and up to this much more on a cable whose drum winds in (N): a servo's Coulomb friction
#: (about 2 % of its rated torque, 0.7 N of cable tension here), which the nominal model lacks.
MPC_FF_FRICTION_MARGIN = 1.0


#: ``mpc-ff``'s reference governor: the tracked height saturates at this depth below the workspace's
#: top (m), blended over ± the width (m): the highest dwell the realistic robot holds steadily.
MPC_FF_CEILING_DEPTH = 0.25
MPC_FF_CEILING_WIDTH = 0.05


def mpc_ff_options(params: RobotParams) -> dict[str, Any]:
    """The :class:`~cspr_gym.baselines.mpc.MPC` options that make ``mpc-ff`` (for the robot
    ``params``): one definition for the registry and for anyone who varies one of them."""
    return {
        "feedforward": True,
        "preview": True,
        "tension_guarantee": True,
        "tension_margin": MPC_FF_TENSION_MARGIN,
        "friction_margin": MPC_FF_FRICTION_MARGIN,
        "lift_schedule": MPC_LIFT_SCHEDULE,
        "reference_ceiling": (params.workspace_z_max - MPC_FF_CEILING_DEPTH, MPC_FF_CEILING_WIDTH),
    }


def _mpc_ff(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .mpc import MPC

    return MPC(params, structure, **mpc_ff_options(params))


def _pid(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .pid import PID

    return PID(params, structure, anti_windup=False)


def _pid_bounded(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .pid import BoundedPID

    return BoundedPID(params, structure)


def _rl(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .rl import RLController

    return RLController(params, structure)  # the shipped agent, baselines/agents/ppo-residual


def _rl_bounded(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .rl import BOUNDED_AGENT, RLController

    return RLController(params, structure, BOUNDED_AGENT)  # baselines/agents/ppo-bounded (docs/rl.md)


def _rl_mpc(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .rl import MPC_AGENT, RLController

    return RLController(params, structure, MPC_AGENT)  # baselines/agents/ppo-mpc: a residual on mpc-ff (docs/rl.md)


def _rl_supervisor(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .rl import SUPERVISOR_AGENT, RLController

    # baselines/agents/ppo-supervisor: a learned blend of mpc-ff, mpc-guarantee and pid-bounded (docs/rl.md);
    # the fall limit at deployment only (trained without it: the shipped weights are those of its config.yml)
    return RLController(params, structure, SUPERVISOR_AGENT, transform_options={"fall_ratio": FALL_RATIO})


def _pid_antiwindup(params: RobotParams, structure: dict[str, slice]) -> PolicyPredictor:
    from .pid import PID

    return PID(params, structure, anti_windup=True)


#: name → factory(nominal params, observation_structure).
CONTROLLERS: dict[str, Factory] = {
    "feedforward": _feedforward,
    "mpc": _mpc,
    "mpc-np80": _mpc_np80,
    "mpc-preview": _mpc_preview,
    "mpc-guarantee": _mpc_guarantee,
    "mpc-ff": _mpc_ff,
    "pid": _pid,
    "pid-antiwindup": _pid_antiwindup,
    "pid-bounded": _pid_bounded,
    "rl": _rl,
    "rl-bounded": _rl_bounded,
    "rl-mpc": _rl_mpc,
    "rl-supervisor": _rl_supervisor,
}


#: name → env options the controller needs (e.g. a preview of the reference); evaluation,
#: training and the leaderboard add them to the scenario's options when they build the env.
ENV_REQUIREMENTS: dict[str, dict[str, Any]] = {
    "mpc-preview": MPC.env_requirements(prediction_horizon=90),
    "mpc-ff": MPC.env_requirements(prediction_horizon=90),
    "rl-mpc": MPC.env_requirements(prediction_horizon=90),  # its base is mpc-ff
    "rl-supervisor": MPC.env_requirements(prediction_horizon=90),  # mpc-ff is one of its bases
}


def _load_class(name: str) -> Any:
    """The class named ``package.module:ClassName``; ValueError naming it if it cannot be imported."""
    module_name, _, class_name = name.partition(":")
    if not all(part.isidentifier() for part in module_name.split(".")) or not class_name.isidentifier():
        raise ValueError(f"controller {name!r}: expected 'package.module:ClassName' (e.g. 'mypkg.ctrl:MyController')")
    if os.getcwd() not in sys.path:  # the current folder is importable too, after everything installed
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except SyntaxError as exc:
        raise ValueError(
            f"cannot load controller {name!r}: a syntax error in {exc.filename}, line {exc.lineno}: {exc.msg}"
        ) from exc
    except Exception as exc:  # the module's own code failed while it was imported
        raise ValueError(
            f"cannot load controller {name!r}: importing {module_name!r} raised {type(exc).__name__}: {exc}"
        ) from exc
    try:
        return getattr(module, class_name)
    except AttributeError as exc:
        raise ValueError(f"cannot load controller {name!r}: module {module_name!r} has no {class_name!r}") from exc


def controller_env_kwargs(name: str) -> dict[str, Any]:
    """Env options controller ``name`` needs: from ``ENV_REQUIREMENTS``, or for a user's
    ``package.module:ClassName`` from the class's ``env_requirements()`` if it has one."""
    if name in ENV_REQUIREMENTS:
        return dict(ENV_REQUIREMENTS[name])
    if ":" in name:
        requirements = getattr(_load_class(name), "env_requirements", None)
        return dict(requirements()) if callable(requirements) else {}
    return {}


def check_controller(name: str) -> None:
    """ValueError for a name that is neither in ``CONTROLLERS`` nor a loadable ``package.module:ClassName``."""
    if name in CONTROLLERS:
        return
    if ":" in name:
        _load_class(name)
        return
    raise ValueError(
        f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)} or 'package.module:ClassName'"
    )


def make_controller(name: str, params: RobotParams, observation_structure: dict[str, slice]) -> Any:
    """Build a controller by name (see ``CONTROLLERS``) or by ``package.module:ClassName``."""
    check_controller(name)
    if name in CONTROLLERS:
        return CONTROLLERS[name](params, observation_structure)
    cls = _load_class(name)
    try:
        controller = cls(params, observation_structure)
    except Exception as exc:
        raise ValueError(
            f"controller {name!r}: {cls.__name__}(params, observation_structure) raised {type(exc).__name__}: {exc}; "
            f"expected __init__(self, params: RobotParams, observation_structure: dict[str, slice])"
        ) from exc
    if not callable(getattr(controller, "predict", None)):
        raise ValueError(f"controller {name!r} has no predict(observation, state, episode_start, deterministic)")
    return controller


def with_requirements(name: str, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` plus the env options controller ``name`` needs; ValueError on a conflicting value."""
    merged = dict(env_kwargs)
    for key, value in controller_env_kwargs(name).items():
        if key in merged and merged[key] != value:
            raise ValueError(f"controller {name!r} needs the env option {key}={value!r}, but {merged[key]!r} was given")
        merged[key] = value
    return merged


def controller_factory(name: str) -> Factory:
    """The factory ``(params, observation_structure) -> controller`` of a name (see :func:`make_controller`)."""
    check_controller(name)

    def factory(params: RobotParams, structure: dict[str, slice]) -> Any:
        return make_controller(name, params, structure)

    return factory


def evaluate(
    controller: Any, reference: str | Reference, seed: int = 0, timeout: float | None = None, **env_kwargs: Any
) -> tuple[Episode, dict[str, float | int | None]]:
    """:func:`cspr_gym.evaluation.evaluate` with controller names: a name of ``CONTROLLERS`` or
    ``package.module:ClassName`` gets the env options it needs and is built from the env's nominal
    robot; an object with ``predict`` (or a factory) is passed on as it is."""
    if isinstance(controller, str):
        env_kwargs = with_requirements(controller, env_kwargs)
        controller = controller_factory(controller)
    return evaluation.evaluate(controller, reference, seed=seed, timeout=timeout, **env_kwargs)
