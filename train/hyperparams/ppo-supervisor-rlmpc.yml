# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the rl-supervisor agent (baselines/agents/ppo-supervisor), a
# learned supervisor over rl-mpc, mpc-guarantee and pid-bounded (baselines/supervisor.py).
# Stage 3 of 3 (train/hyperparams/ppo-supervisor.yml runs the three): resumed from stage 2's
# (ppo-supervisor-gated.yml) model at 120k decisions; rl-mpc instead of mpc-ff where the gate is shut, the gate's
# error threshold at 40 mm instead of 5, and mpc-guarantee instead of the first base where the path it plans
# along rises above the gate's height.
# rl-zoo cannot read `policy` (a class of ours, not one of SB3's names); the rest is its layout.
CSPR-v0:
  n_timesteps: !!float 4e4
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
    # the agent sets the weights of mpc-guarantee's and pid-bounded's tensions against rl-mpc's (clip((a - 0.2)/0.8,
    # 0, 1)), deciding every 25 control periods (50 ms) while every base acts at every one (bumpless); a twin env
    # runs rl-mpc alone on the same path and world (baseline), so that the rewards below charge only what it changes
    # the gate: the action acts only where the reference is above -0.35 m (mpc-ff's governor) or the tracking error
    # exceeds 40 mm (mpc-ff far behind: a fast vertical move), and for 0.5 s after; elsewhere the command is rl-mpc's
    # (its learned reference offset on mpc-ff); where the reference or its preview is
    # above -0.35 m the first base's weight goes to mpc-guarantee (high_base), which reaches the heights mpc-ff's
    # governor forbids
    - cspr_gym.baselines.supervisor.MPCSupervisorFeedback:
        {bases: [rl-mpc, mpc-guarantee, pid-bounded], hold: 25, dead_zone: 0.2, gate_height: -0.35, gate_error: 0.04,
         gate_hold: 0.5, high_base: mpc-guarantee, baseline: true}
    # it observes p_ref - p and v_ref - v (symlog, 0.1 mm and 1 mm/s resolution), and the reference's position,
    # velocity and acceleration (how high the path is, how hard it is driven)
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: false, keep: [reference_position, reference_velocity, reference_acceleration], error_limit: 0.5,
         velocity_error_limit: 2.0, resolution: [0.0001, 0.001, 0.00001]}
    # the contour error (what the leaderboard ranks) and, more, the tracking error (a mass held below the path has
    # a large one), on a log scale at 0.1 mm, relative to the twin's: a log ratio, as the leaderboard scores
    - cspr_gym.bounded_residual.LogTrackingReward: {weight: 0.05, scale: 0.0001, contour_weight: 0.2, relative: true}
    # the plant's tensions outside [T_min, T_max] cost 0.5 per N (worst over the step), a slack cable 1 per step,
    # relative to the twin's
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
