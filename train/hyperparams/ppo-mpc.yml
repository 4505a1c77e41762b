# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the rl-mpc agent (baselines/agents/ppo-mpc), a residual on mpc-ff.
# cspr train --hyperparams train/hyperparams/ppo-mpc.yml --eval-reward shaped (docs/rl.md gives the command of the
# shipped agent). rl-zoo cannot read `policy` (a class of ours, not one of SB3's names); the rest is its layout.
CSPR-v0:
  n_timesteps: !!float 2.5e5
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
    # the agent moves the reference mpc-ff tracks by up to 0.5 mm per axis (no extra force: limit 0), deciding
    # every 5 control periods (10 ms) while mpc-ff acts at every one; a twin env runs mpc-ff alone on the same
    # path and world (baseline), so that the rewards below charge only what the agent changes (baselines/residual.py)
    - cspr_gym.baselines.residual.MPCResidualFeedback: {limit: 0.0, offset_limit: 0.0005, hold: 5, baseline: true}
    # it observes p_ref - p and v_ref - v (symlog, 0.1 mm and 1 mm/s resolution), and the reference's position,
    # velocity and acceleration (where the cables are, which way the path goes, how hard it is driven)
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: false, keep: [reference_position, reference_velocity, reference_acceleration], error_limit: 0.5,
         velocity_error_limit: 2.0, resolution: [0.0001, 0.001, 0.00001]}
    # the contour error (what the leaderboard ranks) and, less, the tracking error, on a log scale at 0.1 mm,
    # relative to mpc-ff's on the twin
    - cspr_gym.bounded_residual.LogTrackingReward: {weight: 0.05, scale: 0.0001, contour_weight: 0.2, relative: true}
    # the plant's tensions outside [T_min, T_max] cost 0.5 per N (worst over the step), a slack cable 1 per step,
    # relative to mpc-ff's on the twin
    - cspr_gym.bounded_residual.PlantBoundsCost: {weight: 0.5, slack_penalty: 1.0, relative: true}
    # +1 per step alive, -300 for leaving the workspace
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_steps: 512
  batch_size: 256
  n_epochs: 5
  learning_rate: !!float 3e-4
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: "dict(log_std_init=-1.5, net_arch=dict(pi=[64, 64], vf=[128, 128]))"
