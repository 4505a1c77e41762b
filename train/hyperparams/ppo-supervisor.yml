# The rl-supervisor agent (baselines/agents/ppo-supervisor) in one command: `cspr train` runs the stages in
# sequence, each resumed from the previous stage's model at its last step and its VecNormalize statistics;
# the last stage's best model is the agent (docs/rl.md gives the command).
# rl-zoo cannot read a staged file; each stage's file is in its layout.
CSPR-v0:
  stages:
    # from scratch, without the gate: gSDE finds mpc-guarantee's gain at the top
    - {hyperparams: ppo-supervisor-sde.yml, timesteps: 80000}
    # the gate on (above -0.35 m or 5 mm behind): its model at 120k is the agent shipped before this stage 3
    - {hyperparams: ppo-supervisor-gated.yml, timesteps: 40000}
    # rl-mpc where the gate is shut, the gate's error threshold at 40 mm, mpc-guarantee above the gate's height
    - {hyperparams: ppo-supervisor-rlmpc.yml, timesteps: 40000}
