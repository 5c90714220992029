"""
Checks of what users and envs hand to an algorithm: observations, recurrent states, episode starts.

SB3 checks the shape of ``predict()``'s observation and refuses a ``(obs, info)`` tuple, but silently casts the
rest: float frames (``preprocess_obs`` divides them by 255 again), integer arrays for a float space, NaN and inf
(they reach the networks and come back as NaN actions), and ``DummyVecEnv`` casts an env's float frame into its
``uint8`` buffer (NaN becomes 0). :func:`check_observation` refuses each of them with a ``TypeError`` (wrong type
or dtype) or a ``ValueError`` (wrong shape, non-finite values) whose message names the field and what was
expected. It is used by ``BEVPolicy.predict``, by :class:`~sb3_latent_safe.common.monitor.CostMonitor` on every
env observation, and by :class:`InputCheckMixin` for any SB3 algorithm.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space

__all__ = ["InputCheckMixin", "check_observation"]


def _image_shapes(space: spaces.Box) -> list[tuple[int, ...]]:
    # SB3 takes image frames channel-first or channel-last (maybe_transpose): accept both layouts
    shape = tuple(space.shape)
    if is_image_space(space, check_channels=False) and len(shape) == 3:
        channel_last = (shape[1], shape[2], shape[0])
        channel_first = (shape[2], shape[0], shape[1])
        return list(dict.fromkeys([shape, channel_last, channel_first]))
    return [shape]


def check_observation(
    observation: Any, space: spaces.Space, field: str = "observation", batched: bool | None = None
) -> np.ndarray:
    """
    Refuse an observation that does not fit ``space`` (no cast, no clipping).

    :param observation: one observation or a batch of them
    :param space: the observation space (``Box``; other spaces are only checked for the ``(obs, info)`` mistake)
    :param field: the name used in the messages (``"observation"``, ``"env 2 observation at step 17"``)
    :param batched: True: a leading batch dimension is required; False: forbidden; None: either
    :return: ``observation`` as a numpy array (not copied)
    :raise TypeError: a tuple or other non-array, or a dtype other than the space's
    :raise ValueError: a shape that is neither the space's nor a batch of it, an empty batch, NaN or inf
    """
    if isinstance(observation, tuple):
        if len(observation) == 2 and isinstance(observation[1], dict):
            raise TypeError(
                f"{field} is an (obs, info) tuple, as returned by a gymnasium reset(): pass only the observation "
                "(gymnasium env: obs, info = env.reset(); SB3 VecEnv: obs = vec_env.reset())"
            )
        raise TypeError(f"{field} must be a numpy array, got a tuple of {len(observation)} items")
    if not isinstance(space, spaces.Box):
        return observation
    if isinstance(observation, dict):
        raise TypeError(f"{field} is a dict but the observation space is {space}")
    if not isinstance(observation, np.ndarray):
        if th_tensor(observation):
            raise TypeError(f"{field} must be a numpy array, got a torch tensor: pass tensor.cpu().numpy()")
        raise TypeError(f"{field} must be a numpy array of dtype {space.dtype}, got {type(observation).__name__}")
    expected_dtype = np.dtype(space.dtype)
    if np.issubdtype(expected_dtype, np.floating):
        if not np.issubdtype(observation.dtype, np.floating):
            raise TypeError(f"{field} must have a float dtype ({expected_dtype}) for {space}, got {observation.dtype}")
    elif observation.dtype != expected_dtype:
        hint = " (float frames: pass the raw uint8 frame, not one scaled to [0, 1])" if expected_dtype == np.uint8 else ""
        raise TypeError(f"{field} must have dtype {expected_dtype} for {space}, got {observation.dtype}{hint}")
    shapes = _image_shapes(space)
    single = observation.shape in shapes
    batch = observation.ndim == len(space.shape) + 1 and observation.shape[1:] in shapes
    if batched is True and not batch or batched is False and not single or not (single or batch):
        wanted = {True: "a batch (n, *shape)", False: "one observation", None: "one observation or a batch (n, *shape)"}
        raise ValueError(
            f"{field} has shape {observation.shape}, expected {wanted[batched]} with shape "
            f"{' or '.join(map(str, shapes))} for {space}"
        )
    if batch and observation.shape[0] == 0:
        raise ValueError(f"{field} is an empty batch, shape {observation.shape}")
    if np.issubdtype(observation.dtype, np.floating) and not np.isfinite(observation).all():
        bad = observation[~np.isfinite(observation)]
        raise ValueError(f"{field} holds {bad.size} non-finite values (e.g. {bad.ravel()[:3].tolist()}); expected finite")
    return observation


def th_tensor(value: Any) -> bool:
    """Whether ``value`` is a torch tensor (without importing torch for a plain check)."""
    return type(value).__module__.startswith("torch")


class InputCheckMixin:
    """
    ``predict()`` that refuses bad observations (:func:`check_observation`) before SB3 sees them; put it before
    the SB3 class in the bases.
    """

    observation_space: spaces.Space

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict`` after :func:`check_observation` (a ``TypeError`` or ``ValueError`` naming the field).

        :param observation: one observation or a batch
        :param state: the recurrent state of the last call, if any
        :param episode_start: where a new episode starts, if recurrent
        :param deterministic: the mode of the action distribution
        :return: the actions and the next state
        """
        check_observation(observation, self.observation_space)
        return super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]
