# SAC on CSPR-v0, rl-zoo layout (keyed by env id). Used by `cspr train --algo sac` and by
# `python -m rl_zoo3.train --algo sac --env CSPR-v0 --gym-packages cspr_gym --conf-file train/hyperparams/sac.yml`.
CSPR-v0:
  n_timesteps: !!float 4e5
  policy: MlpPolicy
  n_envs: 4
  # env: seeded random reference paths (never the paper's four); agent period 5 x 2 ms = 10 ms
  env_kwargs:
    reference: random
    frame_skip: 5
  env_wrapper:
    # the agent corrects the nominal inverse-dynamics feed-forward with a force on the mass, |dF| <= 20 N per
    # axis, clipped so that the nominal commanded tensions stay in [T_min, T_max]
    - cspr_gym.wrappers.ResidualFeedForward: {mode: force, limit: 20.0, bound_tensions: true}
    # it observes only p_ref - p, v_ref - v and their clamped integral (a nonlinear PID: with zero errors
    # its output is a constant that the integral removes), each as symlog with 1 mm, 1 cm/s, 0.1 mm·s resolution
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: true, keep: [], error_limit: 0.1, velocity_error_limit: 1.0, integral_limit: 0.02,
         resolution: [0.001, 0.01, 0.0001]}
    # +1 per step alive, -300 for leaving the workspace (the env's reward is never positive)
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 2000
  ent_coef: auto_0.1
  # gSDE with a small initial noise (std e^-3 = 0.05, 1.5 N): the agent starts as the feed-forward controller
  use_sde: true
  policy_kwargs: "dict(log_std_init=-3, net_arch=[128, 128])"
