"""Training files: rl-zoo-style hyperparameter files (``hyperparams/<algo>.yml``) read by ``cspr train``."""
