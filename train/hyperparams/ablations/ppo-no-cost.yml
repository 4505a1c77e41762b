# Ablation of ppo.yml (docs/rl.md, bounds in the learning problem): no cost on the plant tensions, projection only.
CSPR-v0:
  n_timesteps: !!float 1.5e6
  policy: MlpPolicy
  n_envs: 8
  env_kwargs:
    reference: random
    frame_skip: 5
  env_wrapper:
    # a new path of the training distribution every episode: smooth and fast random splines, circles and
    # lemniscates at random phases and speeds, steps, point-to-point moves (cspr_gym/training_paths.py)
    - cspr_gym.training_paths.TrainingPaths: {smooth: 0.3, fast: 0.2, curves: 0.2, steps: 0.15, moves: 0.15}
    # the agent's force (|F| <= 20 N per axis) corrects a PD law (error limited to 0.2 m) with acceleration
    # feed-forward at the measured pose; the commanded tensions are projected onto [T_min + 0.4 N, T_max - 5 N]
    # (clipped), then Eq. 15 with the reference's motor motion (cspr_gym/bounded_residual.py)
    - cspr_gym.bounded_residual.BoundedResidualFeedback:
        {limit: 20.0, bandwidth: 10.0, error_limit: 0.2, margin_low: 0.4, margin_high: 5.0, projection: clip,
         motor_motion: reference}
    # it observes only p_ref - p, v_ref - v and their clamped integral (symlog, 1 mm, 1 cm/s, 0.1 mm·s resolution),
    # clipped at 0.5 m and 2 m/s so that a step's distance to go stays visible: with zero errors it adds a constant
    # that the integral removes
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: true, keep: [], error_limit: 0.5, velocity_error_limit: 2.0, integral_limit: 0.02,
         resolution: [0.001, 0.01, 0.0001]}
    # the tracking term on a log scale, -0.2·log(1 + |e|/1 mm), instead of the env's -10·|e|
    - cspr_gym.bounded_residual.LogTrackingReward: {weight: 0.2, scale: 0.001}
    # the plant's tensions outside [T_min, T_max] cost 0.5 per N (worst over the step), a slack cable 1 per step
    - cspr_gym.bounded_residual.PlantBoundsCost: {weight: 0.0, slack_penalty: 0.0}
    # +1 per step alive, -300 for leaving the workspace (the env's reward is never positive)
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_steps: 512
  batch_size: 256
  n_epochs: 10
  learning_rate: !!float 3e-4
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: "dict(log_std_init=-2, net_arch=dict(pi=[128, 128], vf=[128, 128]))"
