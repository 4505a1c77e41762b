env_id: CSPR-v0
args:
  algo: ppo
  seed: 0
  total_timesteps: 1000000
  hyperparams: null
  out: runs/ppo-seed0
  scenario: randomized
  resume: null
  n_envs: null
  eval_freq: 20000
  eval_episodes: 4
  eval_seed: 1000000
  checkpoint_freq: 100000
  progress_bar: false
  threads: 1
  device: cpu
hyperparams_file: /work/main/train/hyperparams/ppo.yml
hyperparams:
  n_timesteps: 2000000.0
  policy: MlpPolicy
  n_envs: 8
  env_kwargs:
    reference: random
    frame_skip: 5
  env_wrapper: &id001
  - cspr_gym.wrappers.ResidualFeedForward:
      mode: force
      limit: 20.0
      bound_tensions: true
  - cspr_gym.wrappers.TrackingErrorObservation:
      integral: true
      keep: []
      error_limit: 0.1
      velocity_error_limit: 1.0
      integral_limit: 0.02
      resolution:
      - 0.001
      - 0.01
      - 0.0001
  - cspr_gym.wrappers.AliveBonus:
      bonus: 1.0
      termination_penalty: 300.0
  normalize: '{''norm_obs'': True, ''norm_reward'': True}'
  n_steps: 512
  batch_size: 256
  n_epochs: 10
  learning_rate: 0.0003
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: dict(log_std_init=-2, net_arch=dict(pi=[128, 128], vf=[128, 128]))
total_timesteps: 1000000
n_envs: 8
scenario: randomized
env_kwargs:
  reference: random
  frame_skip: 5
eval_references:
- random-1000000
- random-1000001
- random-1000002
- random-1000003
env_wrapper: *id001
normalize:
  norm_obs: true
  norm_reward: true
  gamma: 0.98
