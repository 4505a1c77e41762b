"""Task-space PID with gravity feed-forward and tension saturation after the fact.

The classical competitor of the paper's MPC (its introduction: "standard industrial controllers
… are not able to embed the positiveness constraints on the cable tensions … leading to the
inclusion of a posteriori saturations"). Per control step (period T_s):

1. Feedback force (N) on the position error ``e = p_ref - p``:
   ``f = K_p·e + K_i·ξ + K_d·(ṗ_ref - ṗ)``, ``ξ`` the integral of ``e``.
2. Desired acceleration ``p̈_des = p̈_ref + f/m`` (the reference acceleration term is optional).
3. Tensions from Eq. 1, ``m·p̈ = m·g - V(p)·T``: ``V(p)·T = m·(g - p̈_des)``, at the measured
   pose (gravity feed-forward included).
4. Saturation to [T_min, T_max], element-wise, after the fact.
5. Motor torques by Eq. 15 from these tensions and the reference motor speeds and
   accelerations (inverse kinematics of the reference), as in the MPC.

Gains by default from pole placement (:func:`pole_placement_gains`). Two variants: plain
saturation (the integral keeps integrating while the tensions are clipped: windup) and
back-calculation anti-windup (``anti_windup=True``).

Beyond the paper, :class:`BoundedPID` (``pid-bounded``) replaces step 4's element-wise clipping
by the projection of the desired acceleration on the accelerations the bounds allow, adds a
braking barrier below the workspace's top, and converts with the plant-tension guarantee.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from cspr_gym import physics
from cspr_gym.params import RobotParams

from .base import Controller, FloatArray
from .boxqp import _box_qp3

__all__ = ["DEFAULT_BANDWIDTH", "PID", "BoundedPID", "guaranteed_torques", "pole_placement_gains", "sampled_axis_loop"]

#: Default closed-loop bandwidth ω_n (rad/s). The unconstrained MPC of the paper (N_p = 90,
#: R_Y = I, R_ΔT = 1e-3·I), linearized at the home pose, has its dominant poles at
#: |s| ≈ 10.7 rad/s (-7.2 ± 7.7j), so 10 rad/s asks the PID for the same speed. It is far below
#: the 2 ms sampling (ω_n·T_s = 0.02: the hold adds ω_n·T_s/2 = 0.6° of phase lag), so the
#: continuous-time design holds; on the paper's 1 m step the tensions saturate either way.
DEFAULT_BANDWIDTH = 10.0


def pole_placement_gains(mass: float, bandwidth: float) -> tuple[float, float, float]:
    """``(K_p, K_i, K_d)`` placing the per-axis loop's three poles at ``s = -ω_n``.

    Per axis, with the gravity feed-forward, the mass is a double integrator ``m·ẍ = f`` and
    the closed loop's characteristic polynomial is ``m·s³ + K_d·s² + K_p·s + K_i``; matching
    ``m·(s + ω_n)³`` gives ``K_p = 3mω_n²`` (N/m), ``K_i = mω_n³`` (N/(m·s)), ``K_d = 3mω_n`` (N·s/m).
    """
    if not (np.isfinite(mass) and mass > 0.0):
        raise ValueError(f"mass must be a finite number > 0 (kg), got {mass!r}")
    if not (np.isfinite(bandwidth) and bandwidth > 0.0):
        raise ValueError(f"bandwidth must be a finite number > 0 (rad/s), got {bandwidth!r}")
    w = float(bandwidth)
    return 3.0 * mass * w**2, mass * w**3, 3.0 * mass * w


def sampled_axis_loop(mass: float, dt: float, kp: float, ki: float, kd: float) -> NDArray[np.float64]:
    """State matrix of one axis's sampled closed loop, state ``[x, ẋ, ξ]``, reference 0.

    Exact ZOH of ``m·ẍ = f`` over ``dt`` (s), ``f(k) = -K_p·x - K_d·ẋ + K_i·ξ`` held over the
    period, ``ξ(k+1) = ξ(k) - dt·x(k)`` (the unsaturated controller of :class:`PID`).
    """
    row_f = np.array([-kp, -kd, ki])
    plant = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [-dt, 0.0, 1.0]])
    gain = np.array([dt**2 / (2.0 * mass), dt / mass, 0.0])
    return plant + np.outer(gain, row_f)


def _axis_gains(value: float | Sequence[float], name: str) -> FloatArray:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape not in ((1,), (3,)):
        raise ValueError(f"{name} must be a number or one per axis (3 numbers), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return np.broadcast_to(arr, (3,)).astype(float)


class PID(Controller):
    """Task-space PID → tensions through the structure matrix → saturation → Eq. 15.

    Args:
        params: the nominal robot.
        observation_structure: the env's ``observation_structure``.
        bandwidth: ω_n (rad/s) of the pole placement used for the gains not given explicitly.
        proportional_gain, integral_gain, derivative_gain: K_p (N/m), K_i (N/(m·s)),
            K_d (N·s/m), a number or one per axis; ``None`` takes the pole-placement value.
        acceleration_feedforward: add the reference acceleration to the desired acceleration
            (default on: the model-based feed-forward the paper's introduction ascribes to
            industrial PID schemes; it leaves the feedback only the model errors). Eq. 15 always
            uses the reference motor speeds and accelerations.
        anti_windup: back-calculation (``True``) or plain saturation (``False``).
        tracking_time: back-calculation time constant T_t (s); ``None``: ``sqrt(T_i·T_d)``
            (Åström–Hägglund), ``√3/ω_n`` for the pole-placement gains.

    Back-calculation rather than conditional integration: the saturation acts on the three
    cable tensions while the integral lives on the three axes, coupled through V(p); the force
    the clipped tensions actually give, ``-V·T_sat``, tells each axis exactly how much of its
    demand was lost, ``ξ̇ = e + (f_achieved - f_desired)/(K_i·T_t)``, with no rule for which axis
    to freeze when one cable saturates.
    """

    name = "pid"

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        *,
        bandwidth: float = DEFAULT_BANDWIDTH,
        proportional_gain: float | Sequence[float] | None = None,
        integral_gain: float | Sequence[float] | None = None,
        derivative_gain: float | Sequence[float] | None = None,
        acceleration_feedforward: bool = True,
        anti_windup: bool = False,
        tracking_time: float | None = None,
    ) -> None:
        super().__init__(params, observation_structure)
        kp0, ki0, kd0 = pole_placement_gains(params.mass, bandwidth)
        self.bandwidth = float(bandwidth)
        self.kp = _axis_gains(kp0 if proportional_gain is None else proportional_gain, "proportional_gain")
        self.ki = _axis_gains(ki0 if integral_gain is None else integral_gain, "integral_gain")
        self.kd = _axis_gains(kd0 if derivative_gain is None else derivative_gain, "derivative_gain")
        m, dt = params.mass, params.control_period
        for axis in range(3):
            kp, ki, kd = self.kp[axis], self.ki[axis], self.kd[axis]
            # Routh–Hurwitz for m·s³ + K_d·s² + K_p·s + K_i: all > 0 and K_d·K_p > m·K_i.
            if kp <= 0.0 or kd <= 0.0 or kd * kp <= m * ki:
                raise ValueError(
                    f"gains of axis {'xyz'[axis]} (K_p={kp}, K_i={ki}, K_d={kd}) give an unstable loop: "
                    f"need K_p > 0, K_d > 0 and K_d·K_p > m·K_i = {m * ki}"
                )
            radius = float(np.max(np.abs(np.linalg.eigvals(sampled_axis_loop(m, dt, kp, ki, kd)))))
            if radius >= 1.0:
                raise ValueError(
                    f"gains of axis {'xyz'[axis]} (K_p={kp}, K_i={ki}, K_d={kd}) are too high for the "
                    f"{dt} s control period: the sampled loop is unstable (spectral radius {radius:.3f})"
                )
        if not isinstance(acceleration_feedforward, bool) or not isinstance(anti_windup, bool):
            raise ValueError("acceleration_feedforward and anti_windup must be True or False")
        self.acceleration_feedforward = acceleration_feedforward
        self.anti_windup = anti_windup
        if tracking_time is None:
            # T_t = sqrt(T_i·T_d) = sqrt(K_d/K_i) with T_i = K_p/K_i, T_d = K_d/K_p; unused where K_i = 0.
            self.tracking_time = np.sqrt(self.kd / np.where(self.ki > 0.0, self.ki, self.kd))
        elif not (np.isfinite(tracking_time) and tracking_time > 0.0):
            raise ValueError(f"tracking_time must be a finite number > 0 (s), got {tracking_time!r}")
        else:
            self.tracking_time = np.full(3, float(tracking_time))
        self.name = "pid-antiwindup" if anti_windup else "pid"
        self.reset()

    def reset(self) -> None:
        """Forget the episode: integral of the error, saturation record, timings."""
        super().reset()
        #: Integral ξ of the position error (m·s).
        self.integral = np.zeros(3)
        #: Tensions before and after the saturation at the last step (N).
        self.last_desired_tensions: FloatArray | None = None
        self.last_tensions: FloatArray | None = None
        #: Control steps of this episode with at least one tension clipped.
        self.saturated_steps = 0

    def desired_acceleration(self, obs: dict[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
        """p̈_des (m/s²) of steps 1–2 and the position error e = p_ref - p (m)."""
        p, v = obs["position"], obs["velocity"]
        error = obs["reference_position"] - p
        force = self.kp * error + self.ki * self.integral + self.kd * (obs["reference_velocity"] - v)
        acc = force / self.params.mass
        if self.acceleration_feedforward:
            acc = acc + obs["reference_acceleration"]
        return acc, error

    def bounded_tensions(self, obs: dict[str, FloatArray], desired: FloatArray) -> FloatArray:
        """Step 4: the tensions within [T_min, T_max] (N); here element-wise saturation."""
        return np.minimum(np.maximum(desired, self.params.tension_min), self.params.tension_max)

    def torques(self, obs: dict[str, FloatArray], tensions: FloatArray) -> FloatArray:
        """Step 5: Eq. 15 with the reference's motor speeds and accelerations (inverse kinematics)."""
        return physics.motion_torques(
            tensions, obs["reference_position"], obs["reference_velocity"], obs["reference_acceleration"], self.params
        )

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """Motor torques (N·m) for one observation."""
        prm = self.params
        p = obs["position"]
        acc, error = self.desired_acceleration(obs)
        desired = physics.inverse_dynamics_tensions(p, acc, prm)  # Eq. 1: V·T = m(g - p̈_des)
        tensions = self.bounded_tensions(obs, desired)
        clipped = bool(np.any(tensions != desired))
        rate = error
        if self.anti_windup and clipped:
            # f_achieved - f_desired = -V·(T_sat - T_des): the force the saturation took away (N).
            lost = -physics.structure_matrix(p, prm) @ (tensions - desired)
            gain = np.where(self.ki > 0.0, self.ki, np.inf)  # no integral, nothing to unwind
            rate = error + lost / (gain * self.tracking_time)
        self.integral = self.integral + prm.control_period * rate
        self.saturated_steps += clipped
        self.last_desired_tensions = desired
        self.last_tensions = tensions
        return self.torques(obs, tensions)


def guaranteed_torques(
    tensions: FloatArray, position: FloatArray, velocity: FloatArray, params: RobotParams, lookahead: float
) -> FloatArray:
    """Eq. 15 with the motor motion the nominal plant will have under ``tensions`` (N): the mass
    acceleration p̈ = g - V(p)·T/m (Eq. 1) from the measured p (m), ṗ (m/s), taken ``lookahead``
    s ahead (p + ṗ·τ + p̈·τ²/2, ṗ + p̈·τ); so the nominal plant's tensions are ``tensions``
    (the plant-tension guarantee; the MPC's compiled form is ``mpc._finish``)."""
    acc = params.gravity_vector - physics.structure_matrix(position, params) @ tensions / params.mass
    ahead = position + velocity * lookahead + 0.5 * acc * lookahead**2
    return physics.motion_torques(tensions, ahead, velocity + acc * lookahead, acc, params)


class BoundedPID(PID):
    """``pid-bounded``: the anti-windup PID made aware of the bounds (beyond the paper).

    Step 4 of :class:`PID` becomes two steps on the desired acceleration a = p̈_des:

    * **Ceiling.** The reference is followed up to ``top_margin`` below the workspace's top (its z
      held there): near the anchors' plane the cables are almost horizontal, the tensions that
      hold the mass exceed T_max and the encoders' forward kinematics is ill-conditioned.
    * **Braking barrier below the workspace's top.** A suspended mass cannot be pulled down: with
      every cable at T_min its downward acceleration is at most
      ``b(p) = g - T_min·Σ_i |u_i,z|/m`` (Eq. 1). Moving up at ṗ_z > 0 it needs ṗ_z²/(2b) to stop,
      so with ``h = z_top - z - ṗ_z²/(2b)`` (z_top = workspace top minus ``top_margin``) the
      barrier condition ḣ >= -γ·h asks ``a_z <= b·(γ·h - ṗ_z)/ṗ_z`` (``barrier_rate`` γ, 1/s);
      a_z is capped there. This is what keeps a fast upward move from leaving the workspace.
    * **Projection on the feasible accelerations.** At the pose p the tensions in [T_min, T_max]
      give the accelerations ``a = g - V(p)·T/m``, a parallelepiped. The closest one to a_des,
      ``min |V·(T - T_des)|² s.t. T_min <= T <= T_max`` (T_des of Eq. 1 for a_des), is a
      3-variable box QP solved exactly (:mod:`.boxqp`): the force keeps its direction as well
      as the bounds allow, instead of the cable-by-cable clipping that turns it.

    The back-calculation anti-windup unwinds the integral by the force the two steps took away.
    Torques by the plant-tension guarantee (:func:`guaranteed_torques`, mid-period), so the
    nominal plant's tensions are the bounded ones; ``tension_margin`` (N, default 0.01: the
    guarantee's drift within a period) keeps them inside [T_min, T_max].
    """

    name = "pid-bounded"

    def __init__(
        self,
        params: RobotParams,
        observation_structure: dict[str, slice],
        *,
        top_margin: float = 0.3,
        barrier_rate: float = 10.0,
        guarantee_lookahead: float = 0.5,
        tension_margin: float = 0.01,
        **pid_options: object,
    ) -> None:
        super().__init__(params, observation_structure, anti_windup=True, **pid_options)  # type: ignore[arg-type]
        for label, value in (("top_margin", top_margin), ("barrier_rate", barrier_rate)):
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{label} must be a finite number > 0, got {value!r}")
        if not (np.isfinite(guarantee_lookahead) and 0.0 <= guarantee_lookahead <= 2.0):
            raise ValueError(f"guarantee_lookahead must be in [0, 2] control periods, got {guarantee_lookahead!r}")
        span = params.tension_max - params.tension_min
        if not (np.isfinite(tension_margin) and 0.0 <= tension_margin < span / 2.0):
            raise ValueError(f"tension_margin must be in [0, {span / 2.0}) N, got {tension_margin!r}")
        self.tension_margin = float(tension_margin)
        self.top_margin = float(top_margin)
        self.barrier_rate = float(barrier_rate)
        self.guarantee_lookahead = float(guarantee_lookahead)
        self.name = "pid-bounded"
        self._z_top = params.workspace.z_max - self.top_margin
        self._qp = (
            np.empty((3, 3)),
            np.empty(3),
            np.full(3, params.tension_min + self.tension_margin),
            np.full(3, params.tension_max - self.tension_margin),
        )
        self._solution = np.empty((2, 3))
        self._scratch = np.empty((4, 3))

    def reset(self) -> None:
        """Forget the episode (see :meth:`PID.reset`); counts barrier steps too."""
        super().reset()
        #: Control steps of this episode where the braking barrier capped a_z.
        self.barrier_steps = 0
        #: Control steps where V(p) at the measured pose was singular (the last torques were held).
        self.singular_steps = 0
        self._last_torques: FloatArray | None = None

    def control(self, obs: dict[str, FloatArray]) -> FloatArray:
        """:meth:`PID.control` on the reference held below the ceiling (``z_top``: its z there,
        ṙ_z = r̈_z = 0); where the measured pose makes V(p) singular, the last torques."""
        if obs["reference_position"][2] > self._z_top:
            obs = dict(obs)
            for name in ("reference_position", "reference_velocity", "reference_acceleration"):
                obs[name] = obs[name].copy()
            obs["reference_position"][2] = self._z_top
            obs["reference_velocity"][2] = 0.0
            obs["reference_acceleration"][2] = 0.0
        try:
            torques = super().control(obs)
        except np.linalg.LinAlgError:
            self.singular_steps += 1
            if self._last_torques is None:
                raise
            return self._last_torques
        self._last_torques = torques
        return torques

    def bounded_tensions(self, obs: dict[str, FloatArray], desired: FloatArray) -> FloatArray:
        """The barrier on a_z, then the exact projection on the feasible accelerations (N)."""
        prm = self.params
        p, v = obs["position"], obs["velocity"]
        structure = physics.structure_matrix(p, prm)
        target = desired
        rising = float(v[2])
        if rising > 0.0:
            braking = prm.gravity - prm.tension_min * float(np.sum(np.abs(structure[2]))) / prm.mass
            if braking > 0.0:
                margin = self._z_top - float(p[2]) - rising**2 / (2.0 * braking)
                cap = braking * (self.barrier_rate * margin - rising) / rising
                acc = prm.gravity_vector - structure @ desired / prm.mass  # the a of T_des (Eq. 1)
                if acc[2] > cap:
                    acc[2] = cap
                    target = physics.inverse_dynamics_tensions(p, acc, prm)
                    self.barrier_steps += 1
        hessian, linear, lower, upper = self._qp
        np.matmul(structure.T, structure, out=hessian)
        np.matmul(hessian, target, out=linear)
        np.negative(linear, out=linear)
        if not _box_qp3(hessian, linear, lower, upper, self._solution, self._scratch):
            return np.clip(target, lower, upper)
        return self._solution[0].copy()

    def torques(self, obs: dict[str, FloatArray], tensions: FloatArray) -> FloatArray:
        """Eq. 15 with the plant's motor motion (:func:`guaranteed_torques`)."""
        tau = self.guarantee_lookahead * self.params.control_period
        return guaranteed_torques(tensions, obs["position"], obs["velocity"], self.params, tau)
