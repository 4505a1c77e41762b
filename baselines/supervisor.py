"""A learned supervisor over the model-based controllers: the agent blends their tensions.

Where the bounds bind, the registered controllers differ by centimetres, and none is best
everywhere: ``mpc-ff`` is the most accurate on feasible paths but its strict plant-bound margins
and its reference governor (``reference_ceiling``) hold it back on fast or high paths,
``mpc-guarantee`` reaches heights the governor forbids, ``pid-bounded`` follows fast vertical
moves closer. A 0.5 mm reference offset (``rl-mpc``) cannot bridge that. :class:`MPCSupervisor`
runs the bases side by side every control period (2 ms) and the agent's action sets the weights
of their tensions:

    w_k = clip((a_k - d)/(1 - d), 0, 1) for the bases after the first (k = 1 … K-1), d a dead
    zone, scaled down to a sum of 1 if they exceed it, w_0 = 1 - Σ w_k;   T = Σ_k w_k·T_k,

then the torques by Eq. 15 with the plant's motor motion under T (the plant-tension guarantee,
mid-period, as every base here converts), so the blend's nominal plant tensions are the blend of
tensions. A zero action gives ``mpc-ff``'s command, bit for bit; a pure choice (one weight 1)
gives that base's own torques.

**Bumpless.** Every base runs every period on the measured state, whatever is applied. Each MPC
then gets the applied tensions as its previous ones (:meth:`MPC.set_applied_tensions`: the
embedded integrator's T(k-1) and ``mpc-ff``'s correction δ continue from what the plant got),
and the PID's integral is unwound by back-calculation against the applied command (the force
the applied tensions did not give, as its own anti-windup does against its saturation): a base
switched in continues from the plant's state instead of a plan it never applied.

This is a *supervisor over baselines*, not a new control law: the agent learns which of the
registered controllers to trust, and how much, from the tracking state (docs/rl.md says so).
:class:`MPCSupervisorFeedback` is its training wrapper, :class:`MPCResidualFeedback`'s machinery
(held decisions, a twin under ``mpc-ff`` alone for relative rewards).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics
from cspr_gym.params import RobotParams

from .base import FloatArray
from .mpc import MPC
from .pid import PID, guaranteed_torques
from .registry import ENV_REQUIREMENTS, make_controller
from .residual import MPCResidual, MPCResidualFeedback, checked_inputs
from .tension_rate import TensionFallLimit

#: The bases a supervisor may blend: registered controllers that expose the tensions they command.
SUPERVISED = ("mpc-ff", "mpc-guarantee", "pid-bounded", "rl-mpc")
#: The bases of a supervisor unless told otherwise.
DEFAULT_BASES = ("mpc-ff", "mpc-guarantee", "pid-bounded")
#: The bases a zero action may apply (the first): ``mpc-ff``, or ``rl-mpc`` (a learned reference offset on it).
FIRST_BASES = ("mpc-ff", "rl-mpc")


def blend_weights(action: NDArray[Any], count: int, dead_zone: float = 0.0) -> FloatArray:
    """The ``count`` weights (sum 1) of an action of ``count - 1`` numbers: w_k = clip((a_k - d)/(1 - d), 0, 1)
    for k >= 1 (d the ``dead_zone``), scaled to a sum of at most 1, and the first base gets the rest."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)[: count - 1]
    rest = np.clip((a - dead_zone) / (1.0 - dead_zone), 0.0, 1.0)
    total = float(np.sum(rest))
    if total > 1.0:
        rest = rest / total
    return np.concatenate([[1.0 - min(total, 1.0)], rest])


class MPCSupervisor:
    """Raw observation and action in [-1, 1]^(K-1) → (command, zero) motor torques (N·m); stateful.

    Arguments: the *nominal* robot, the env's ``observation_structure`` (with ``mpc-ff``'s
    preview), ``bases``: registered controllers of :data:`SUPERVISED`, the first (``mpc-ff`` or
    ``rl-mpc``, :data:`FIRST_BASES`) the one a zero action applies, ``hold``: control periods per
    decision (the action is held, every base acts every period), ``lookahead``: where in the period
    Eq. 15 takes the plant's motion (control periods; the bases' own 0.5), ``bumpless``: each base
    continues from the applied command (False: from its own, for the comparison in docs/rl.md),
    ``dead_zone`` d in [0, 1): an action a_k <= d gives base k no weight (a policy whose mean sits
    near zero is the first base). The gate (off unless ``gate_height`` or ``gate_error`` is given)
    lets the action act only where ``mpc-ff`` is measured to lose, and applies the first base alone
    elsewhere, whatever the action: it opens where the reference is higher than ``gate_height`` (m:
    where ``mpc-ff``'s reference governor holds the mass below the path) or the tracking error
    |p_ref - p| exceeds ``gate_error`` (m: ``mpc-ff`` falling behind where the bounds bind), and
    stays open for ``gate_hold`` s counted from the last period that opened it. ``high_base`` (one
    of the bases after the first, with ``gate_height``): wherever the reference or its preview
    (:meth:`planned_height`) is above ``gate_height`` the first base's weight goes to it, so that
    there the agent blends only the others (``mpc-guarantee`` where ``mpc-ff``'s governor would park
    the mass below the path; switched in once the plan, not yet the reference, reaches that height,
    the mass not yet pulled below the path). ``rl-mpc`` as the
    first base runs its own network every 5 periods (:class:`~cspr_gym.baselines.rl.RLController`),
    its ``mpc-ff`` continuing from the applied tensions as the other MPCs do. ``fall_ratio`` ρ in
    [0, 1): the blended tensions may fall by at most (1 - ρ)·(T(k-1) - T_min) per period
    (:mod:`~cspr_gym.baselines.tension_rate`, for the elastic cables' ringing), applied before Eq. 15,
    and every MPC base plans within the same limit (its QP's fall bound, ρ replacing the base's own);
    0 (default, as trained): no limit, the MPC bases unlimited.

    Call :meth:`torques` once per control period, in order. A non-finite observation holds the
    last command; a base whose command is not finite restarts and gets no weight this period.
    ``last_weights`` are the weights applied at the last period.
    """

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        bases: tuple[str, ...] | list[str] = DEFAULT_BASES,
        hold: int = 5,
        lookahead: float = 0.5,
        bumpless: bool = True,
        dead_zone: float = 0.0,
        gate_height: float | None = None,
        gate_error: float | None = None,
        gate_hold: float = 0.5,
        high_base: str | None = None,
        fall_ratio: float = 0.0,
    ) -> None:
        names = tuple(bases)
        if len(names) < 2 or len(set(names)) != len(names) or any(b not in SUPERVISED for b in names):
            raise ValueError(f"bases must be 2 or more distinct names of {SUPERVISED}, got {list(bases)!r}")
        if names[0] not in FIRST_BASES:
            raise ValueError(f"the first base (a zero action) must be one of {FIRST_BASES}, got {names[0]!r}")
        if any(b in FIRST_BASES for b in names[1:]):
            raise ValueError(f"only the first base may be one of {FIRST_BASES}, got {list(names)!r}")
        if not (isinstance(hold, int) and not isinstance(hold, bool) and hold >= 1):
            raise ValueError(f"hold must be an integer >= 1 (control periods per decision), got {hold!r}")
        if not (np.isfinite(lookahead) and 0.0 <= lookahead <= 2.0):
            raise ValueError(f"lookahead must be in [0, 2] control periods, got {lookahead!r}")
        if not isinstance(bumpless, bool):
            raise ValueError(f"bumpless must be True or False, got {bumpless!r}")
        self.bumpless = bumpless
        if not (np.isfinite(dead_zone) and 0.0 <= dead_zone < 1.0):
            raise ValueError(f"dead_zone must be in [0, 1), got {dead_zone!r}")
        self.dead_zone = float(dead_zone)
        for label, value in (("gate_height", gate_height), ("gate_error", gate_error)):
            if value is not None and not np.isfinite(value):
                raise ValueError(f"{label} must be a finite number (m) or None, got {value!r}")
        if gate_error is not None and gate_error <= 0.0:
            raise ValueError(f"gate_error must be > 0 (m), got {gate_error!r}")
        if not (np.isfinite(gate_hold) and gate_hold >= 0.0):
            raise ValueError(f"gate_hold must be a time >= 0 (s), got {gate_hold!r}")
        self.gate_height = None if gate_height is None else float(gate_height)
        self.gate_error = None if gate_error is None else float(gate_error)
        if high_base is not None and (high_base not in names[1:] or gate_height is None):
            raise ValueError(
                f"high_base must be one of the bases after the first, {list(names[1:])}, with a gate_height; "
                f"got {high_base!r} (gate_height {gate_height!r})"
            )
        #: Above ``gate_height`` the first base's weight goes to this base (index), if any.
        self._high_base = None if high_base is None else names.index(high_base)
        self._gate_periods = round(float(gate_hold) / params.control_period)
        self._open_for = 0
        self.bases = names
        #: The base a zero action applies (``mpc-ff``).
        self.base = names[0]
        self.hold = hold
        self.params = params
        self.structure = dict(observation_structure)
        self.controllers = [make_controller(b, params, observation_structure) for b in names]
        #: The fall limit of the blended tensions (ρ = 0: none).
        self.fall_limit = TensionFallLimit(params, fall_ratio)
        for controller in self.controllers:
            mpc = _inner_mpc(controller)
            if mpc is not None:
                mpc.set_fall_ratio(self.fall_limit.ratio)
        self.action_size = len(names) - 1
        self._tau = float(lookahead) * params.control_period
        self._last = np.zeros(3)
        self.last_weights = blend_weights(np.zeros(self.action_size), len(names))

    @staticmethod
    def env_requirements() -> dict[str, Any]:
        """Env options the bases need (``mpc-ff``'s preview, ``frame_skip=1``)."""
        return dict(ENV_REQUIREMENTS["mpc-ff"])

    def reset(self) -> None:
        """Start an episode: every base forgets its state."""
        for c in self.controllers:
            c.reset()
        self._last = np.zeros(3)
        self._open_for = 0
        self.fall_limit.reset()
        self.last_weights = blend_weights(np.zeros(self.action_size), len(self.bases))

    def gate(self, obs: FloatArray) -> bool:
        """Whether the action acts at this period (one call per period: the gate's hold counts down)."""
        if self.gate_height is None and self.gate_error is None:
            return True
        s = self.structure
        reference = obs[s["reference_position"]]
        high = self.gate_height is not None and float(reference[2]) > self.gate_height
        behind = self.gate_error is not None and float(np.linalg.norm(reference - obs[s["position"]])) > self.gate_error
        if high or behind:
            self._open_for = self._gate_periods + 1
        self._open_for = max(self._open_for - 1, 0)
        return high or behind or self._open_for > 0

    def planned_height(self, obs: FloatArray) -> float:
        """The highest point (m) of the reference and its preview (what ``mpc-ff`` plans along)."""
        s = self.structure
        height = float(obs[s["reference_position"]][2])
        if "preview" in s:
            height = max(height, float(np.max(obs[s["preview"]][2::3])))
        return height

    def _base_step(self, k: int, obs: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """(torques, tensions) of base k for this period, or None if its command is not finite."""
        controller = self.controllers[k]
        try:
            torques = np.array(controller.control_observation(obs), dtype=np.float64)
        except np.linalg.LinAlgError:  # pid-bounded at a singular pose with no command to hold yet
            torques = np.full(3, np.nan)
        mpc = _inner_mpc(controller)
        tensions = controller.last_tensions if mpc is None else mpc.last_tensions
        if tensions is None or not (np.all(np.isfinite(torques)) and np.all(np.isfinite(tensions))):
            controller.reset()
            return None
        return torques, np.asarray(tensions, dtype=np.float64).copy()

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(command, zeros) motor torques (N·m) for one raw observation: one step of every base."""
        obs, a = checked_inputs(observation, action, self.action_size)
        if not np.all(np.isfinite(obs)):
            return self._last.copy(), np.zeros(3)
        steps = [self._base_step(k, obs) for k in range(len(self.controllers))]
        weights = blend_weights(a if self.gate(obs) else np.zeros_like(a), len(self.bases), self.dead_zone)
        if self._high_base is not None and self.planned_height(obs) > self.gate_height:  # type: ignore[operator]
            # the path mpc-ff plans along enters its governor's zone, where it holds the mass below the path:
            # its share to high_base, before the governed plan has pulled the mass down
            weights[self._high_base] += weights[0]
            weights[0] = 0.0
        alive = np.array([s is not None for s in steps])
        if not np.any(alive):
            return self._last.copy(), np.zeros(3)
        weights = np.where(alive, weights, 0.0)
        if weights.sum() <= 0.0:  # the chosen bases failed this period: the first that did not
            weights[int(np.flatnonzero(alive)[0])] = 1.0
        weights /= weights.sum()
        chosen = np.flatnonzero(weights == 1.0)
        p, v = obs[self.structure["position"]], obs[self.structure["velocity"]]
        command: FloatArray | None = None
        if chosen.size == 1:  # one base: its own command, bit for bit
            command, applied = steps[int(chosen[0])]  # type: ignore[misc]
        else:
            applied = sum(w * s[1] for w, s in zip(weights, steps, strict=True) if s is not None and w > 0.0)
        limited = False
        if self.fall_limit.ratio > 0.0:
            bounded = self.fall_limit.apply(applied, p)
            limited = not np.array_equal(bounded, applied)
            if limited:  # the blend fell faster than the cables ring down: Eq. 15 of the limited tensions
                applied, command = bounded, None
        if command is None:
            command = guaranteed_torques(applied, p, v, self.params, self._tau)  # Eq. 15, plant motion
        if self.bumpless:
            # a limited command is no base's own: every base continues from it
            self._bumpless(obs, applied, steps, np.zeros_like(weights) if limited else weights)
        self.last_weights = weights
        self._last = command
        return command.copy(), np.zeros(3)

    def _bumpless(
        self,
        obs: FloatArray,
        applied: FloatArray,
        steps: list[tuple[FloatArray, FloatArray] | None],
        weights: FloatArray,
    ) -> None:
        """Each base that was not applied alone continues from the applied tensions (N)."""
        for k, (controller, step) in enumerate(zip(self.controllers, steps, strict=True)):
            if step is None or weights[k] == 1.0:
                continue
            mpc = _inner_mpc(controller)
            if mpc is not None:
                mpc.set_applied_tensions(applied)
            elif isinstance(controller, PID) and controller.anti_windup:
                # back-calculation against the command: ξ̇ gains (f_applied - f_own)/(K_i·T_t), the
                # force the applied tensions did not give (Eq. 1: f = -V(p)·T), on top of its own step
                prm = self.params
                matrix = physics.structure_matrix(obs[self.structure["position"]], prm)
                lost = -matrix @ (applied - step[1])
                gain = np.where(controller.ki > 0.0, controller.ki, np.inf)
                controller.integral = controller.integral + prm.control_period * lost / (
                    gain * controller.tracking_time
                )


def _inner_mpc(controller: Any) -> MPC | None:
    """The MPC that computes a base's tensions: the base itself, or ``rl-mpc``'s ``mpc-ff`` (the
    MPC of its residual transform); None for the PID."""
    if isinstance(controller, MPC):
        return controller
    mpc = getattr(getattr(controller, "residual", None), "mpc", None)
    return mpc if isinstance(mpc, MPC) else None


class BaseAlone:
    """A registered controller as a transform with no action (the twin of a supervisor whose first
    base is ``rl-mpc``): ``torques(observation, action)`` is its command and zeros, ``hold``
    control periods a decision."""

    action_size = 0

    def __init__(self, controller: Any, hold: int) -> None:
        self.controller, self.hold = controller, hold

    def reset(self) -> None:
        """Start an episode."""
        self.controller.reset()

    def torques(self, observation: NDArray[Any], action: NDArray[Any]) -> tuple[FloatArray, FloatArray]:
        """(command, zeros) motor torques (N·m) for one raw observation; the action is ignored."""
        return np.array(self.controller.control_observation(np.asarray(observation, np.float64))), np.zeros(3)


class MPCSupervisorFeedback(MPCResidualFeedback):
    """The agent blends the bases' tensions (:class:`MPCSupervisor`) instead of commanding torques.

    Action: ``Box(-1, 1, (K-1,), float32)``, the weights of the bases after ``mpc-ff``; one step
    is ``hold`` control periods. Options: those of :class:`MPCSupervisor` and ``baseline``: a twin
    under ``mpc-ff`` alone for relative rewards (see :class:`MPCResidualFeedback`).
    ``info["weights"]``: the weights applied at the step's last period.
    """

    @classmethod
    def controller_transform(
        cls, params: RobotParams, observation_structure: dict[str, slice], **options: Any
    ) -> MPCSupervisor:
        """The transform this wrapper applies, for a controller on raw observations (RLController)."""
        options.pop("baseline", None)
        return MPCSupervisor(params, observation_structure, **options)

    @classmethod
    def base_transform(cls, params: RobotParams, observation_structure: dict[str, slice], **options: Any) -> Any:
        """The first base alone (what a zero action applies), held as the agent's decisions:
        ``mpc-ff`` as a residual that is never moved, ``rl-mpc`` as the registered controller."""
        hold = int(options.get("hold", 5))
        first = next(iter(options.get("bases", DEFAULT_BASES)))
        if first == "mpc-ff":
            return MPCResidual(params, observation_structure, limit=0.0, offset_limit=1e-3, hold=hold)
        return BaseAlone(make_controller(first, params, observation_structure), hold)

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float32], Any, bool, bool, dict[str, Any]]:
        """:meth:`MPCResidualFeedback.step`, with the applied weights in ``info``."""
        obs, reward, terminated, truncated, info = super().step(action)
        info["weights"] = self.residual.last_weights.copy()
        return obs, reward, terminated, truncated, info
