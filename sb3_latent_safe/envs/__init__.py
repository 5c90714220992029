"""SafeBEV driving environments on highway-env: BEV observation, continuous action, paper reward, safety costs."""

from sb3_latent_safe.envs.costs import COST_COMPONENTS, INFRACTIONS
from sb3_latent_safe.envs.factory import make_safe_highway_env, safe_env_class
from sb3_latent_safe.envs.mix import TEST_MIX, TRAIN_MIX, ScenarioMix
from sb3_latent_safe.envs.registration import ENV_IDS, MIXES, make_safe_env, register_envs
from sb3_latent_safe.envs.safe_driving import SAFE_DRIVING_DEFAULTS, SafeDrivingMixin
from sb3_latent_safe.envs.scenarios import SCENARIOS

register_envs()

__all__ = [
    "ENV_IDS",
    "MIXES",
    "TEST_MIX",
    "TRAIN_MIX",
    "ScenarioMix",
    "make_safe_highway_env",
    "safe_env_class",
    "COST_COMPONENTS",
    "INFRACTIONS",
    "SAFE_DRIVING_DEFAULTS",
    "SCENARIOS",
    "SafeDrivingMixin",
    "make_safe_env",
    "register_envs",
]
