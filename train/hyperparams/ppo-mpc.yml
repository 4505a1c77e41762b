# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the rl-mpc agent (baselines/agents/ppo-mpc), a residual on mpc-ff.
# cspr train --hyperparams train/hyperparams/ppo-mpc.yml (docs/rl.md gives the command of the shipped agent).
# rl-zoo cannot read `policy` (a class of ours, not one of SB3's names); the rest is its layout.
CSPR-v0:
  n_timesteps: !!float 1e6
  # SB3's MlpPolicy with the action mean at exactly zero at the start: the untrained agent is mpc-ff
  policy: cspr_gym.baselines.residual:ZeroMeanPolicy
  n_envs: 8
  env_kwargs:
    reference: random
    # mpc-ff acts every control period and reads the next 90 reference positions (its preview)
    frame_skip: 1
    preview_steps: 90
    preview_stride: 1
  env_wrapper:
    # a new path of the training distribution every episode (cspr_gym/training_paths.py)
    - cspr_gym.training_paths.TrainingPaths: {smooth: 0.3, fast: 0.2, curves: 0.2, steps: 0.15, moves: 0.15}
    # the agent's force (|F| <= 10 N per axis) corrects mpc-ff's tensions; the total is projected onto
    # [T_min + 0.3 N, T_max - 0.3 N] with up to 0.5 N more room for friction, Eq. 15 as mpc-ff (baselines/residual.py)
    - cspr_gym.baselines.residual.MPCResidualFeedback:
        {limit: 10.0, margin_low: 0.3, margin_high: 0.3, friction_margin: 0.5}
    # it observes p_ref - p, v_ref - v and their clamped integral (symlog, 0.1 mm, 1 mm/s, 0.01 mm·s resolution),
    # and the reference's velocity and acceleration (which way the path goes, how hard it is driven)
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: true, keep: [reference_velocity, reference_acceleration], error_limit: 0.5,
         velocity_error_limit: 2.0, integral_limit: 0.02, resolution: [0.0001, 0.001, 0.00001]}
    # the contour error (what the leaderboard ranks) and, less, the tracking error, on a log scale at 0.1 mm
    - cspr_gym.bounded_residual.LogTrackingReward: {weight: 0.05, scale: 0.0001, contour_weight: 0.2}
    # the plant's tensions outside [T_min, T_max] cost 0.5 per N (worst over the step), a slack cable 1 per step
    - cspr_gym.bounded_residual.PlantBoundsCost: {weight: 0.5, slack_penalty: 1.0}
    # +1 per step alive, -300 for leaving the workspace
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_steps: 1024
  batch_size: 512
  n_epochs: 5
  learning_rate: !!float 1e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.0
  policy_kwargs: "dict(log_std_init=-2.0, net_arch=dict(pi=[64, 64], vf=[128, 128]))"
