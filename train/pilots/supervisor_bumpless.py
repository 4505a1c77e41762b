"""rl-supervisor's bumpless transfer (docs/rl.md): the supervisor switches mpc-ff -> mpc-guarantee -> pid-bounded
-> mpc-ff on the paper's circle (realistic, seed 0) at 2, 3 and 4 s, with and without bumpless transfer; prints
the largest change of the commanded torques at each switch and the contour error after the first one.

    python train/pilots/supervisor_bumpless.py
"""

from __future__ import annotations

import numpy as np

from cspr_gym.baselines.registry import ENV_REQUIREMENTS
from cspr_gym.baselines.supervisor import MPCSupervisor
from cspr_gym.scenarios import make_env

SCHEDULE = [(0.0, (0.0, 0.0)), (2.0, (1.0, 0.0)), (3.0, (0.0, 1.0)), (4.0, (0.0, 0.0))]  # (t (s), action)


def main() -> None:
    """Run the schedule with and without bumpless transfer and print the torque jumps."""
    for bumpless in (True, False):
        env = make_env("circle", scenario="realistic", **ENV_REQUIREMENTS["mpc-ff"])
        u = env.unwrapped
        sup = MPCSupervisor(u.nominal_params, u.observation_structure, bumpless=bumpless)  # type: ignore[attr-defined]
        obs, _ = env.reset(seed=0)
        sup.reset()
        jumps, contour, last = [], [], None
        for k in range(3000):  # 6 s at 2 ms
            t = k * 0.002
            action = [a for start, a in SCHEDULE if start <= t + 1e-9][-1]
            command, _ = sup.torques(obs, np.array(action))
            if last is not None and any(abs(t - start) < 1e-9 for start, _ in SCHEDULE[1:]):
                jumps.append(float(np.abs(command - last).max()))
            last = command
            obs, _, terminated, truncated, info = env.step(command.astype(np.float32))
            if t >= 2.0:
                contour.append(float(info["contour_error"]))
            if terminated or truncated:
                break
        c = 1e3 * np.array(contour)
        print(
            f"bumpless={bumpless}: largest torque change at the switches (N·m) {np.round(jumps, 3).tolist()}; "
            f"contour error after 2 s: RMS {np.sqrt(np.mean(c**2)):.3f} mm, max {c.max():.3f} mm"
        )


if __name__ == "__main__":
    main()
