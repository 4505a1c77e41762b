"""The native vector environment of ``CSPR-v0``: N robots in one :class:`~cspr_gym.envs.simulation.Simulation`.

``gym.make_vec("CSPR-v0", num_envs=N, vectorization_mode="vector_entry_point")`` builds it. It
steps all robots in the same compiled kernels as the single env (no second copy of the
equations) and behaves like ``SyncVectorEnv`` over N :class:`~cspr_gym.envs.cspr_env.CSPREnv`:
same observations, rewards, flags and infos, with ``reset(seed=s)`` seeding robot i as a single
env reset with seed ``s + i``.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from cspr_gym.envs.cspr_env import ConfigView, CSPREnv, check_options, episode_reference
from cspr_gym.envs.layout import (
    INFO_FLAG_VECTORS,
    INFO_FLOAT_SCALARS,
    INFO_FLOAT_VECTORS,
    INFO_NAMES,
    N_FLAG_ROWS,
    N_FLOAT_ROWS,
    STEP_FLAGS,
    StepResult,
)
from cspr_gym.envs.simulation import Simulation
from cspr_gym.envs.threads import ThreadChoice
from cspr_gym.references import Reference

_NON_FINITE = STEP_FLAGS["non_finite"].start
_AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED)
_FLOAT_COLUMNS = [*INFO_FLOAT_SCALARS, *INFO_FLOAT_VECTORS]
_VECTOR_ROWS = [(name, sl.start // 3) for name, sl in INFO_FLOAT_VECTORS]  # whole rows of 3 (layout)
_FLAG_ROWS = [(name, sl.start // 3) for name, sl in INFO_FLAG_VECTORS]
_COLUMNS = {name: ("out", column) for name, column in _FLOAT_COLUMNS} | {
    name: ("flags", sl) for name, sl in INFO_FLAG_VECTORS
}
_NONE = np.zeros(0, dtype=np.int64)  # no robot
_MASK_NAMES = {name: f"_{name}" for name in INFO_NAMES}
#: A step's entries that are views of its results, in the order of the info: the scalar columns
#: of ``out``, its rows of 3, the flags' rows of 3 (each getter takes them in one C call).
_VIEW_NAMES = tuple(name for name, _ in [*INFO_FLOAT_SCALARS, *_VECTOR_ROWS, *_FLAG_ROWS])
_SCALAR_COLUMNS = operator.itemgetter(*(column for _, column in INFO_FLOAT_SCALARS))
_VECTOR_ROW_INDEX = operator.itemgetter(*(row for _, row in _VECTOR_ROWS))
_FLAG_ROW_INDEX = operator.itemgetter(*(row for _, row in _FLAG_ROWS))
assert min(len(INFO_FLOAT_SCALARS), len(_VECTOR_ROWS), len(_FLAG_ROWS)) > 1, "itemgetter(one item) gives no tuple"
#: Every step entry's mask name (:meth:`CSPRVectorEnv._all_step_infos`' entries, in its order).
_ALL_STEP_MASKS = tuple(
    _MASK_NAMES[name] for name in (*_VIEW_NAMES, "tension_min", "tension_max", "termination_reason")
)
assert _ALL_STEP_MASKS == tuple(_MASK_NAMES[name] for name in INFO_NAMES if name != "observation_clipped")
#: The entries of ``cspr_env.reset_info``, in its order; those that are numbers for all robots,
#: and the state's columns of those that are its rows.
_RESET_INFO_ORDER = (
    "reference_name", "position", "motor_angles", "motor_speeds", "tensions", "tension_min", "tension_max", "time",
    "true_params",
)  # fmt: skip
_RESET_NUMBERS = frozenset(("tension_min", "tension_max", "time"))
_RESET_STATE_COLUMNS = {"position": slice(0, 3), "motor_angles": slice(6, 9), "motor_speeds": slice(9, 12)}
_RESET_COLUMN_NAMES = ("position", "motor_angles", "motor_speeds", "tensions")
_RESET_COLUMNS_SET = frozenset(_RESET_COLUMN_NAMES)
#: The entries of a robot's reset info (:meth:`CSPRVectorEnv._add_reset_infos`): a step's entries
#: of these names hold the values of the robots reset in it too, so they need masks of their own.
RESET_INFO_NAMES = frozenset(_RESET_INFO_ORDER)


class CSPRVectorEnv(ConfigView, VectorEnv[NDArray[np.float32], NDArray[np.float32], NDArray[Any]]):
    r"""
    ## Description

    N independent robots of ``CSPR-v0`` (see :class:`~cspr_gym.envs.cspr_env.CSPREnv` for the
    robot, the spaces with units, the reward and the episode), simulated together: one call
    steps all of them in compiled code.

    ## Spaces

    `single_action_space` and `single_observation_space` are the single env's; `action_space` is
    `Box(-C_max, C_max, (N, 3), float32)` (N·m), `observation_space` the (N, D) batch.

    ## Autoreset

    `metadata["autoreset_mode"]` is `AutoresetMode.NEXT_STEP` (Gymnasium's default): the step
    after a robot's episode ended returns its reset observation, reward 0, terminated and
    truncated False and the reset's info entries, and ignores that robot's action (it must still
    be finite). With `autoreset_mode=AutoresetMode.DISABLED` the caller resets ended robots with
    `reset(options={"reset_mask": mask})`.

    ## Info

    A dict of arrays over the robots with a boolean `_key` mask each (Gymnasium's vector
    convention): the single env's step entries for the robots that stepped, its reset entries
    (`reference_name`, `true_params`, ...) for those that were reset. `info_keys` (a sequence
    of step entry names, settable later) builds only those step entries, with the same values
    and masks, for a consumer that reads a few (the SB3 adapter asks for its own); None, the
    default, builds them all. The reset entries are always complete.

    ## Arguments

    `num_envs` (N >= 1), `autoreset_mode`, `num_threads` (robots are split into that many ranges
    stepped in parallel by numba's threads; default: one thread below 256 robots, else one per CPU
    up to 8, used only while they are measured to be faster than one, see
    `cspr_gym.envs.threads.ThreadChoice`; the results do not depend on it), and, by keyword,
    every argument of `CSPREnv` (`reference`, `params`, `nominal_params`, `preview_steps`, ...,
    `randomization`), checked by it. Rendering is not supported (`render_mode` must be None;
    render a single `CSPREnv`).

    ## Seeding

    `reset(seed=s)` seeds robot i with `s + i` (a list gives one seed per robot), exactly as
    `SyncVectorEnv` seeds its sub-envs: robot i then follows the trajectory of `CSPREnv` reset
    with that seed, autoresets included (they continue robot i's generator).

    ## Reset options

    `reference` (a name, a `Reference` or `"random"`, for every robot reset) or a list of N of
    them, robot i's at index i (an entry of a robot not in the mask is not read: None will do),
    so that robots reset together on paths of their own in one call; `reset_mask` ((N,) bool).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}  # noqa: RUF012 (as in VectorEnv)

    def __init__(
        self,
        num_envs: int = 1,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        num_threads: int | None = None,
        info_keys: Sequence[str] | None = None,
        **env_args: Any,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if env_args.get("render_mode") is not None:
            shown = env_args["render_mode"]
            raise ValueError(f"the vector env does not render (render_mode must be None), got {shown!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in _AUTORESET_MODES:
            raise ValueError(
                f"autoreset_mode must be one of {[m.value for m in _AUTORESET_MODES]}, got {autoreset_mode!r}"
            )
        try:  # the single env checks the arguments and builds the world once
            single = CSPREnv(**env_args)
        except TypeError as exc:
            raise ValueError(f"unknown argument of CSPR-v0 ({exc}); see CSPREnv for the arguments") from None
        self.config = single.config
        self.default_reference = single.default_reference
        self.single_action_space = single.action_space
        self.single_observation_space = single.observation_space
        self.num_envs = int(num_envs)
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.render_mode = None
        self._sim = Simulation(self.config, self.num_envs, num_threads)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._obs: NDArray[np.float32] | None = None
        # info entries that are the same at every step: built once, read-only
        self._tension_bounds = (
            _read_only(np.full(self.num_envs, self.params.tension_min)),
            _read_only(np.full(self.num_envs, self.params.tension_max)),
        )
        self._no_reasons = _read_only(np.full(self.num_envs, None, dtype=object))
        self._everyone = _read_only(np.ones(self.num_envs, dtype=bool))  # the mask of a step without resets
        self._nobody = _read_only(np.zeros(self.num_envs, dtype=bool))  # copied, cheaper than np.zeros
        self._info_keys: tuple[str, ...] | None = None
        self.info_keys = info_keys

    @property
    def info_keys(self) -> tuple[str, ...] | None:
        """The step info entries built (None: all of them, the default; see the class)."""
        return self._info_keys

    @info_keys.setter
    def info_keys(self, keys: Sequence[str] | None) -> None:
        if keys is None:
            self._info_keys = None
            return
        if isinstance(keys, str) or not all(isinstance(k, str) for k in keys):
            raise ValueError(f"info_keys must be None or a sequence of step info names, got {keys!r}")
        unknown = [k for k in keys if k not in INFO_NAMES]
        if unknown:
            raise ValueError(f"info_keys {unknown} are not step info entries; expected some of {list(INFO_NAMES)}")
        self._info_keys = tuple(dict.fromkeys(keys))

    @property
    def references(self) -> list[Reference | None]:
        """The reference of each robot's current episode."""
        return list(self._sim.references)

    @property
    def state(self) -> NDArray[np.float64]:
        """A copy of the robots' true 12-states (N, 12), ``[p, ṗ, θ, θ̇]`` (m, m/s, rad, rad/s),
        for tests and logging: a controller sees the observation only."""
        return self._sim.state.copy()

    @property
    def num_threads(self) -> int:
        """How many robot ranges the simulation steps in parallel when it runs in threads."""
        return self._sim.num_threads

    @property
    def thread_choice(self) -> ThreadChoice:
        """Whether steps run in one thread or in ``num_threads``, and how many did
        (:class:`~cspr_gym.envs.threads.ThreadChoice`; read it, do not change it)."""
        return self._sim.threads

    # --- Gymnasium vector API -------------------------------------------------------------
    def _rng(self, i: int) -> np.random.Generator:
        rng = self._rngs[i]
        if rng is None:
            rng, _ = seeding.np_random()
            self._rngs[i] = rng
        return rng

    def _reset_robots(
        self, robots: NDArray[np.int64], options: dict[str, Any] | None, result: StepResult | None = None
    ) -> None:
        """Start a new episode of each robot of ``robots`` (ascending); ``result``: the step they
        did not take (their rows become a reset robot's, see ``Simulation.reset_robots``)."""
        each = robots.tolist()
        chosen = None if options is None else options.get("reference")
        default = self.default_reference
        fixed = default if (options is None or "reference" not in options) and isinstance(default, Reference) else None
        if fixed is not None:  # nothing to build; a generator only where the reset draws from it
            drawn = [self._rng(i) for i in each] if self._sim.draws_at_reset else [None] * len(each)
            self._sim.reset_robots(robots, [fixed] * len(each), drawn, result)
            return
        rngs = [self._rng(i) for i in each]
        if isinstance(chosen, (list, tuple)):  # robot i's at index i
            references = [
                episode_reference(default, {"reference": chosen[i]}, rng, self.params)
                for i, rng in zip(each, rngs, strict=True)
            ]
        else:
            references = [episode_reference(default, options, rng, self.params) for rng in rngs]
        self._sim.reset_robots(robots, references, rngs, result)

    def _add_reset_infos(self, infos: dict[str, Any], robots: NDArray[np.int64]) -> None:
        """Gymnasium's ``_add_info(infos, reset_info(sim, i), i)`` for each robot i of ``robots``
        (ascending), in one pass over them: the same keys in the same order, values, dtypes and
        ``_key`` masks. An entry ``infos`` has already is a step's entry that holds the reset
        robots' values and covers them in its mask (:meth:`_step_infos` of a step with resets):
        it is left as it is, where ``_add_info`` would write the same values into it."""
        n = self.num_envs
        sim, p = self._sim, self.params
        each = robots.tolist()
        # the new entries are rows of two new arrays (one numpy call each instead of one an entry):
        # their masks, and the (N, 3) float64 columns
        at: int | NDArray[np.int64] = each[0] if len(each) == 1 else robots  # an int indexes faster
        # a step's entries (infos not empty) cover the others
        missing = [key for key in _RESET_INFO_ORDER if key not in infos] if infos else _RESET_INFO_ORDER
        masks = np.zeros((len(missing), n), dtype=bool)
        masks[:, at] = True
        columns = np.zeros((len(_RESET_COLUMN_NAMES), n, 3)) if not _RESET_COLUMNS_SET.isdisjoint(missing) else None
        for k, key in enumerate(missing):
            if key == "reference_name" or key == "true_params":  # one object per robot
                array = np.empty(n, dtype=object)  # None for every robot
                if key == "reference_name":
                    for i in each:
                        array[i] = sim.references[i].name  # type: ignore[union-attr]
                else:
                    for i in each:
                        array[i] = sim.true_params[i]
            elif key in _RESET_NUMBERS:  # one number for all
                value = p.tension_min if key == "tension_min" else p.tension_max if key == "tension_max" else 0.0
                array = np.zeros(n) if type(value) is float else _info_column(value, n)  # float64 for a float
                array[at] = value
            else:  # rows of (N, 3) float64 columns
                assert columns is not None
                array = columns[_RESET_COLUMN_NAMES.index(key)]
                array[at] = sim.tensions[at] if key == "tensions" else sim.state[at, _RESET_STATE_COLUMNS[key]]
            infos[key], infos[f"_{key}"] = array, masks[k]

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every robot, or those of ``options["reset_mask"]`` (Gymnasium vector API).

        ``seed``: None, an int (robot i gets ``seed + i``) or one seed per robot.
        ``options``: ``reference`` (as for the single env, or a list of N: robot i's at index i)
        and ``reset_mask`` ((N,) bool).
        """
        n = self.num_envs
        check_options(options, ("reference", "reset_mask"))
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        elif isinstance(seed, (list, tuple)) and len(seed) == n:
            seeds = list(seed)
        else:
            raise ValueError(f"seed must be None, an int or a list of {n} seeds, got {seed!r}")
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,)):
                raise ValueError(f"options['reset_mask'] must be a ({n},) bool array with a True value, got {mask!r}")
            robots = mask.nonzero()[0]  # np.flatnonzero without its Python
            if not len(robots):
                raise ValueError(f"options['reset_mask'] must be a ({n},) bool array with a True value, got {mask!r}")
        else:
            robots = np.arange(n)
        chosen = None if options is None else options.get("reference")
        if isinstance(chosen, (list, tuple)) and len(chosen) != n:
            raise ValueError(f"options['reference'] as a list needs one reference per robot ({n}), got {len(chosen)}")
        infos: dict[str, Any] = {}
        if seed is not None:
            for i in robots.tolist():
                if seeds[i] is not None:
                    self._rngs[i], _ = seeding.np_random(seeds[i])
        self._reset_robots(robots, options)
        self._add_reset_infos(infos, robots)
        self._autoreset[robots] = False
        # every robot observed anew, into a new array: the others' observations are those their
        # last step returned (the same kernel on the same state and readings)
        self._obs = self._sim.observe()
        return self._obs, infos

    def step(
        self, actions: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        """Step every robot; robots whose episode ended at the previous step are reset instead
        (next-step autoreset). ValueError, before anything moves, for actions that are not
        finite or not of shape (N, 3)."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        result = self._sim.step(actions)
        next_step = self.autoreset_mode is AutoresetMode.NEXT_STEP
        resetting = self._autoreset.nonzero()[0] if next_step else _NONE  # np.flatnonzero without its Python
        if len(resetting):
            # the robots also stepped, wastefully: their reset overwrites everything they did,
            # their rows of the step's results included
            self._reset_robots(resetting, None, result)
            stepped = self._everyone.copy()
            stepped[resetting] = False
            stepped.flags.writeable = False  # one shared read-only mask, except where resets add to it
            any_stepped = len(resetting) < self.num_envs
        else:
            stepped, any_stepped = self._everyone, True
        # rows of a new array (the kernel wrote them contiguous; a reset robot's as its rows of the result)
        terminated, truncated, clipped = result.ends
        infos = self._step_infos(result, stepped, terminated, len(resetting) > 0) if any_stepped else {}
        if len(resetting):
            self._add_reset_infos(infos, resetting)
        # a new array every step, which the env never writes into nor reads again: no copy
        self._obs = self._sim.observe()
        wanted = self._info_keys is None or "observation_clipped" in self._info_keys
        if wanted and any_stepped:  # as the single env's step info: robots that reset have no such entry
            infos["observation_clipped"] = clipped & stepped
            infos["_observation_clipped"] = stepped.copy()
        self._autoreset = terminated | truncated
        return self._obs, result.rewards, terminated, truncated, infos

    def _step_infos(
        self, result: StepResult, stepped: NDArray[np.bool_], terminated: NDArray[np.bool_], resets: bool
    ) -> dict[str, Any]:
        """The step's info entries of the robots that stepped (some: ``stepped``, read-only),
        each with its ``_key`` mask. In a step with ``resets`` (the robots that did not step),
        an entry that is also a reset info entry holds the reset robots' values too (the
        simulation wrote them into the step's result; the tension bounds are the same numbers),
        and its mask covers every robot (its own array, as Gymnasium's ``_add_info`` makes it)."""
        if self._info_keys is None:
            infos = self._all_step_infos(result, resets, terminated)
        else:
            infos = self._some_step_infos(result, resets, terminated, self._info_keys)
        if resets:
            everyone = self._everyone
            infos.update(
                {_MASK_NAMES[name]: everyone.copy() if name in RESET_INFO_NAMES else stepped for name in list(infos)}
            )
        elif self._info_keys is None:
            infos.update(dict.fromkeys(_ALL_STEP_MASKS, stepped))
        else:
            infos.update(dict.fromkeys([_MASK_NAMES[name] for name in infos], stepped))
        return infos

    def _all_step_infos(
        self, result: StepResult, separate_masks: bool, terminated: NDArray[np.bool_]
    ) -> dict[str, Any]:
        """Every step entry, without masks (see :meth:`_step_infos`)."""
        out, flags, n = result.out, result.flags, self.num_envs
        # the same views as out[:, column], out[:, 3r:3r + 3] and flags[:, 3r:3r + 3]: rows of the
        # transposed arrays, taken by operator.itemgetter in C (no Python per entry)
        by_row = out.reshape(n, N_FLOAT_ROWS, 3).transpose(1, 0, 2)
        flags_by_row = flags.reshape(n, N_FLAG_ROWS, 3).transpose(1, 0, 2)
        views = (*_SCALAR_COLUMNS(out.T), *_VECTOR_ROW_INDEX(by_row), *_FLAG_ROW_INDEX(flags_by_row))
        infos: dict[str, Any] = dict(zip(_VIEW_NAMES, views, strict=True))
        if separate_masks:  # the resets' infos write their tension bounds into these
            infos["tension_min"], infos["tension_max"] = (bound.copy() for bound in self._tension_bounds)
        else:
            infos["tension_min"], infos["tension_max"] = self._tension_bounds
        infos["termination_reason"] = self._reasons(result, terminated)
        return infos

    def _some_step_infos(
        self, result: StepResult, separate_masks: bool, terminated: NDArray[np.bool_], keys: tuple[str, ...]
    ) -> dict[str, Any]:
        """The step entries ``keys`` (``observation_clipped`` aside: :meth:`step` adds it), the
        same arrays as :meth:`_all_step_infos` gives them."""
        arrays = {"out": result.out, "flags": result.flags}
        infos: dict[str, Any] = {}
        for name in keys:
            if name in _COLUMNS:
                source, column = _COLUMNS[name]
                infos[name] = arrays[source][:, column]
            elif name in ("tension_min", "tension_max"):
                bound = self._tension_bounds[name == "tension_max"]
                infos[name] = bound.copy() if separate_masks else bound
            elif name == "termination_reason":
                infos[name] = self._reasons(result, terminated)
        return infos

    def _reasons(self, result: StepResult, terminated: NDArray[np.bool_]) -> NDArray[Any]:
        """Each robot's ``termination_reason`` of this step (None where its episode goes on),
        from its ``terminated`` flag: an episode terminates exactly when the state is not
        finite or has left the workspace (``kernels.evaluate``)."""
        ended = terminated.nonzero()[0].tolist()
        if not ended:
            return self._no_reasons
        reasons = np.empty(self.num_envs, dtype=object)  # None for every robot
        non_finite = result.flags[:, _NON_FINITE]
        for i in ended:
            reasons[i] = "non_finite_state" if non_finite[i] else "left_workspace"
        return reasons

    def __repr__(self) -> str:
        return f"CSPRVectorEnv(num_envs={self.num_envs})"


def _info_column(value: Any, num_envs: int) -> NDArray[Any]:
    """A new info entry over ``num_envs`` robots for values like ``value``: the array Gymnasium's
    ``VectorEnv._add_info`` makes for it (zeros of its type or its array's dtype and shape, else
    an object array of None)."""
    if type(value) in (int, float, bool) or isinstance(value, np.number):
        return np.zeros(num_envs, dtype=type(value))
    if isinstance(value, np.ndarray):
        return np.zeros((num_envs, *value.shape), dtype=value.dtype)
    return np.full(num_envs, None, dtype=object)


def _read_only(arr: NDArray[Any]) -> NDArray[Any]:
    """``arr``, no longer writeable (an info entry shared by every step)."""
    arr.flags.writeable = False
    return arr
