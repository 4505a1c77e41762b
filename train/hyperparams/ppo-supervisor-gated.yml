# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the rl-supervisor agent (baselines/agents/ppo-supervisor), a
# learned supervisor over mpc-ff, mpc-guarantee and pid-bounded (baselines/supervisor.py).
# Stage 2 of 2: the gate on, resumed from stage 1's (ppo-supervisor-sde.yml) 80k checkpoint (docs/rl.md gives
# both commands).
# rl-zoo cannot read `policy` (a class of ours, not one of SB3's names); the rest is its layout.
CSPR-v0:
  n_timesteps: !!float 6e4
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
    # the agent sets the weights of mpc-guarantee's and pid-bounded's tensions against mpc-ff's (clip((a - 0.2)/0.8,
    # 0, 1)), deciding every 25 control periods (50 ms) while every base acts at every one (bumpless); a twin env
    # runs mpc-ff alone on the same path and world (baseline), so that the rewards below charge only what it changes
    # the gate: the action acts only where the reference is above -0.35 m (mpc-ff's governor) or the tracking error
    # exceeds 5 mm, and for 0.5 s after; elsewhere the command is mpc-ff's
    - cspr_gym.baselines.supervisor.MPCSupervisorFeedback:
        {bases: [mpc-ff, mpc-guarantee, pid-bounded], hold: 25, dead_zone: 0.2, gate_height: -0.35, gate_error: 0.005,
         gate_hold: 0.5, baseline: true}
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
  # gSDE: the exploration noise is a function of the state, redrawn every 8 decisions (0.4 s), so a blend
  # explored is held long enough to move the mass (independent noise every 50 ms averages out in the plant)
  use_sde: true
  sde_sample_freq: 8
  policy_kwargs: "dict(log_std_init=-2.5, net_arch=dict(pi=[64, 64], vf=[128, 128]))"
