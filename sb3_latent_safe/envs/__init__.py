"""SafeBEV driving environments on highway-env: BEV observation, continuous action, paper reward, safety costs."""

from sb3_latent_safe.envs.costs import COST_COMPONENTS, INFRACTIONS
from sb3_latent_safe.envs.registration import make_safe_env, register_envs
from sb3_latent_safe.envs.safe_driving import SAFE_DRIVING_DEFAULTS, SafeDrivingMixin
from sb3_latent_safe.envs.scenarios import SCENARIOS

register_envs()

__all__ = [
    "COST_COMPONENTS",
    "INFRACTIONS",
    "SAFE_DRIVING_DEFAULTS",
    "SCENARIOS",
    "SafeDrivingMixin",
    "make_safe_env",
    "register_envs",
]
