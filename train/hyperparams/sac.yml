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
    # the agent corrects the nominal inverse-dynamics feed-forward with a force on the mass, |dF| <= 20 N per axis
    - cspr_gym.wrappers.ResidualFeedForward: {mode: force, limit: 20.0}
    # it observes p_ref - p, v_ref - v, their clamped integral, the position and the reference acceleration
    - cspr_gym.wrappers.TrackingErrorObservation: {integral: true, error_limit: 0.05, velocity_error_limit: 0.5, integral_limit: 0.01}
    # +1 per step alive (the env's reward is never positive)
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0}
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  learning_rate: !!float 3e-4
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.01
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  ent_coef: auto
  policy_kwargs: "dict(net_arch=[128, 128])"
