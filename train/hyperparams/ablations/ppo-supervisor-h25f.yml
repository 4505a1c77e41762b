# A pilot of rl-supervisor (docs/rl.md, "How we got there"); the shipped agent: ppo-supervisor-sde.yml then ppo-supervisor-gated.yml.
# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the rl-supervisor agent (baselines/agents/ppo-supervisor), a
# learned supervisor over mpc-ff, mpc-guarantee and pid-bounded (baselines/supervisor.py).
# cspr train --hyperparams train/hyperparams/ppo-supervisor.yml --eval-reward shaped (docs/rl.md gives the command of
# the shipped agent). rl-zoo cannot read `policy` (a class of ours, not one of SB3's names); the rest is its layout.
CSPR-v0:
  n_timesteps: !!float 6e5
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
    # a new path of the training distribution every episode (cspr_gym/training_paths.py), with the `top` family:
    # rises to -0.3 ... -0.07 m, where mpc-ff's reference governor holds the mass below the path
    - cspr_gym.training_paths.TrainingPaths: {smooth: 0.2, fast: 0.2, curves: 0.15, steps: 0.1, moves: 0.2, top: 0.15}
    # the agent sets the weights of mpc-guarantee's and pid-bounded's tensions against mpc-ff's (clip(a, 0, 1)),
    # deciding every 5 control periods (10 ms) while every base acts at every one (bumpless); a twin env runs
    # mpc-ff alone on the same path and world (baseline), so that the rewards below charge only what the agent changes
    - cspr_gym.baselines.supervisor.MPCSupervisorFeedback:
        {bases: [mpc-ff, mpc-guarantee, pid-bounded], hold: 25, dead_zone: 0.2, baseline: true}
    # it observes p_ref - p and v_ref - v (symlog, 0.1 mm and 1 mm/s resolution), and the reference's position,
    # velocity and acceleration (how high the path is, how hard it is driven)
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: false, keep: [reference_position, reference_velocity, reference_acceleration], error_limit: 0.5,
         velocity_error_limit: 2.0, resolution: [0.0001, 0.001, 0.00001]}
    # the contour error (what the leaderboard ranks) and, more, the tracking error (a mass held below the path has
    # a large one), on a log scale at 0.1 mm, relative to mpc-ff's on the twin: a log ratio, as the leaderboard scores
    - cspr_gym.bounded_residual.LogTrackingReward: {weight: 0.05, scale: 0.0001, contour_weight: 0.2, relative: true}
    # the plant's tensions outside [T_min, T_max] cost 0.5 per N (worst over the step), a slack cable 1 per step,
    # relative to mpc-ff's on the twin
    - cspr_gym.bounded_residual.PlantBoundsCost: {weight: 0.5, slack_penalty: 1.0, relative: true}
    # +1 per step alive, -300 for leaving the workspace
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': True}"
  n_steps: 64
  batch_size: 128
  n_epochs: 10
  learning_rate: !!float 1e-3
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: "dict(log_std_init=-1.0, net_arch=dict(pi=[64, 64], vf=[128, 128]))"
