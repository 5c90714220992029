"""
A small CNN features extractor for the model-free baselines on BEV frames of any size (SB3's ``NatureCNN`` needs
at least 36 px and is slow on a CPU).

Use it through ``policy_kwargs``::

    PPO("CnnPolicy", env, policy_kwargs=dict(features_extractor_class=BEVCNN,
                                             features_extractor_kwargs=dict(features_dim=128)))
"""

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

__all__ = ["BEVCNN"]


class BEVCNN(BaseFeaturesExtractor):
    """
    Stride-2 3x3 convolutions (ReLU), flattened, then a linear layer with ReLU to ``features_dim``.

    :param observation_space: channel-first image space (SB3 transposes channel-last envs)
    :param features_dim: size of the output
    :param channels: output channels of each convolution (each halves the frame size)
    :param normalized_image: as ``NatureCNN``'s: True when the frames are already floats in [0, 1]
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        features_dim: int = 256,
        channels: tuple[int, ...] = (16, 32, 64),
        normalized_image: bool = False,
    ):
        if not is_image_space(observation_space, check_channels=False, normalized_image=normalized_image):
            raise ValueError(f"BEVCNN needs a channel-first image observation space, got {observation_space}")
        if features_dim < 1 or not channels or any(c < 1 for c in channels):
            raise ValueError(f"features_dim and channels must be positive, got {features_dim}, {channels}")
        super().__init__(observation_space, features_dim)
        layers: list[nn.Module] = []
        previous = observation_space.shape[0]
        for width in channels:
            layers += [nn.Conv2d(previous, width, kernel_size=3, stride=2, padding=1), nn.ReLU()]
            previous = width
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        with th.no_grad():
            n_flatten = self.cnn(th.as_tensor(observation_space.sample()[None]).float()).shape[1]
        self.linear = nn.Sequential(nn.Linear(n_flatten, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.linear(self.cnn(observations))
