# PPO on CSPR-v0, rl-zoo layout (keyed by env id): the present agent, rl (baselines/agents/ppo-residual).
# `cspr train --hyperparams train/hyperparams/ppo-residual.yml --eval-paths random --eval-episodes 4 ...` (its
# command.txt has the rest); residual force on the nominal feed-forward, smooth random paths only.
CSPR-v0:
  n_timesteps: !!float 2e6
  policy: MlpPolicy
  n_envs: 8
  env_kwargs:
    reference: random
    frame_skip: 5
  env_wrapper:
    - cspr_gym.wrappers.ResidualFeedForward: {mode: force, limit: 20.0, bound_tensions: true}
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: true, keep: [], error_limit: 0.1, velocity_error_limit: 1.0, integral_limit: 0.02,
         resolution: [0.001, 0.01, 0.0001]}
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
