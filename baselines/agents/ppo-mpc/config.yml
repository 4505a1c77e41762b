env_id: CSPR-v0
args:
  algo: ppo
  seed: 13
  total_timesteps: 300000
  hyperparams: train/hyperparams/ppo-mpc.yml
  out: /work/wt/rl-runs/ppo-mpc-dyn-seed13
  scenario: randomized-dynamics
  resume: null
  n_envs: null
  vec_env: dummy
  eval_freq: 50000
  eval_episodes: 10
  eval_seed: 1000000
  eval_reward: shaped
  eval_paths: training
  checkpoint_freq: 100000
  progress_bar: false
  threads: 1
  device: cpu
hyperparams_file: train/hyperparams/ppo-mpc.yml
hyperparams:
  n_timesteps: 250000.0
  policy: cspr_gym.baselines.residual:ZeroMeanPolicy
  n_envs: 8
  env_kwargs:
    reference: random
    frame_skip: 1
    preview_steps: 90
    preview_stride: 1
  env_wrapper: &id001
  - cspr_gym.training_paths.TrainingPaths:
      smooth: 0.3
      fast: 0.2
      curves: 0.2
      steps: 0.15
      moves: 0.15
  - cspr_gym.baselines.residual.MPCResidualFeedback:
      limit: 0.0
      offset_limit: 0.0005
      hold: 5
      baseline: true
  - cspr_gym.wrappers.TrackingErrorObservation:
      integral: false
      keep:
      - reference_position
      - reference_velocity
      - reference_acceleration
      error_limit: 0.5
      velocity_error_limit: 2.0
      resolution:
      - 0.0001
      - 0.001
      - 1.0e-05
  - cspr_gym.bounded_residual.LogTrackingReward:
      weight: 0.05
      scale: 0.0001
      contour_weight: 0.2
      relative: true
  - cspr_gym.bounded_residual.PlantBoundsCost:
      weight: 0.5
      slack_penalty: 1.0
      relative: true
  - cspr_gym.wrappers.AliveBonus:
      bonus: 1.0
      termination_penalty: 300.0
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  n_steps: 512
  batch_size: 256
  n_epochs: 5
  learning_rate: 0.0003
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  policy_kwargs: dict(log_std_init=-1.5, net_arch=dict(pi=[64, 64], vf=[128, 128]))
total_timesteps: 300000
n_envs: 8
scenario: randomized-dynamics
env_kwargs:
  reference: random
  frame_skip: 1
  preview_steps: 90
  preview_stride: 1
eval_references:
- validation-1000000-fast
- validation-1000001-fast
- validation-1000002-fast
- validation-1000003-curves
- validation-1000004-smooth
- validation-1000005-moves
- validation-1000006-smooth
- validation-1000007-steps
- validation-1000008-steps
- validation-1000009-curves
env_wrapper: *id001
normalize:
  norm_obs: true
  norm_reward: true
  gamma: 0.98
