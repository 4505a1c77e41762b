"""cspr-gym: the 3-cable suspended parallel robot of Bettega et al. (2022) as Gymnasium environments."""

from gymnasium.envs.registration import register, registry

from cspr_gym.params import RobotParams, Workspace

__version__ = "0.1.0"
#: The registered id of the environment.
ENV_ID = "CSPR-v0"
__all__ = ["ENV_ID", "RobotParams", "Workspace", "__version__"]

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="cspr_gym.envs:CSPREnv",
        vector_entry_point="cspr_gym.envs:CSPRVectorEnv",
        # One episode per reference; the env truncates at the reference's end itself.
        max_episode_steps=None,
        # Gymnasium's PassiveEnvChecker is left broken by a first reset that raises (a bad option):
        # every later step fails with "cannot unpack non-iterable NoneType". The env passes
        # gymnasium.utils.env_checker.check_env in tests/test_env.py instead.
        disable_env_checker=True,
    )
