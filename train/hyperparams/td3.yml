# TD3 on CSPR-v0, rl-zoo layout (keyed by env id). Used by `cspr train --algo td3` and by
# `python -m rl_zoo3.train --algo td3 --env CSPR-v0 --gym-packages cspr_gym --conf-file train/hyperparams/td3.yml`.
# Same env and wrappers as sac.yml; exploration by Gaussian action noise.
CSPR-v0:
  n_timesteps: !!float 4e5
  policy: MlpPolicy
  n_envs: 4
  env_kwargs:
    reference: random
    frame_skip: 5
  env_wrapper:
    - cspr_gym.wrappers.ResidualFeedForward: {mode: force, limit: 20.0, bound_tensions: true}
    - cspr_gym.wrappers.TrackingErrorObservation:
        {integral: true, keep: [], error_limit: 0.1, velocity_error_limit: 1.0, integral_limit: 0.02,
         resolution: [0.001, 0.01, 0.0001]}
    - cspr_gym.wrappers.AliveBonus: {bonus: 1.0, termination_penalty: 300.0}
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  noise_type: normal
  noise_std: 0.1
  learning_rate: !!float 1e-3
  buffer_size: 300000
  batch_size: 256
  gamma: 0.98
  tau: 0.005
  train_freq: 1
  gradient_steps: 1
  learning_starts: 5000
  policy_kwargs: "dict(net_arch=[128, 128])"
