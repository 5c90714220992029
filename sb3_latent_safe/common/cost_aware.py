"""``CostAwareMixin``: what every cost-aware algorithm of the package adds to SB3's env wrapping and callbacks."""

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_latent_safe.common.callbacks import with_episode_cost_callback
from sb3_latent_safe.common.monitor import CostMonitor

__all__ = ["CostAwareMixin"]


class CostAwareMixin:
    """
    Put before the SB3 base class (``class CostPPO(CostAwareMixin, ..., PPO)``): a single gym env gets a
    :class:`~sb3_latent_safe.common.monitor.CostMonitor` instead of SB3's ``Monitor``, and ``learn()`` logs
    ``rollout/ep_cost_mean`` and ``rollout/cost_rate`` beside ``ep_rew_mean`` unless the caller's callbacks already do.
    """

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # As SB3's, but a single env gets a CostMonitor, so rollout/ep_cost_mean is logged without extra setup.
        if not isinstance(env, VecEnv) and monitor_wrapper:
            env = _patch_env(env)
            if not is_wrapped(env, Monitor):
                env = CostMonitor(env)
        return OnPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        return super()._init_callback(with_episode_cost_callback(callback), progress_bar)  # type: ignore[misc]
