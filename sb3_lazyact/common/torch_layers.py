"""Features extractors for observations SB3's own extractors do not fit."""

import gymnasium as gym
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_lazyact.common.validation import check_int_at_least


class MinAtarCNN(BaseFeaturesExtractor):
    """
    Small CNN for MinAtar's ``10 x 10 x C`` observations (SB3's ``NatureCNN`` needs at least 36 x 36 pixels):
    one ``Conv2d(C -> n_filters, 3, stride 1)`` with ReLU, flatten, ``Linear(-> features_dim)`` with ReLU,
    the network of the MinAtar paper (Young and Tian, 2019).

    MinAtar's observations are boolean ``Box`` images that are not image spaces for SB3 (no ``uint8``), so
    SB3 neither transposes nor rescales them: they arrive here as floats in ``{0, 1}``, channel-last, and
    this extractor moves the channels first itself (``channels_last=True``).

    Use it through ``policy_kwargs``::

        LazyPPO("MlpPolicy", env, policy_kwargs=dict(features_extractor_class=MinAtarCNN, net_arch=[]))

    :param observation_space: A 3-d ``Box`` observation space
    :param features_dim: Number of features (output of the linear layer)
    :param n_filters: Number of convolution filters
    :param channels_last: Observations are ``(H, W, C)``; False for ``(C, H, W)``
    """

    def __init__(
        self,
        observation_space: gym.Space,
        features_dim: int = 128,
        n_filters: int = 16,
        channels_last: bool = True,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(
                f"MinAtarCNN needs a 3-d Box observation space (H, W, C), got observation_space={observation_space}"
            )
        for name, value in (("features_dim", features_dim), ("n_filters", n_filters)):
            check_int_at_least(name, value, 1)
        super().__init__(observation_space, features_dim)
        self.channels_last = channels_last
        if channels_last:
            height, width, n_channels = observation_space.shape
        else:
            n_channels, height, width = observation_space.shape
        if height < 3 or width < 3:
            raise ValueError(
                f"MinAtarCNN needs images of at least 3 x 3 pixels (a 3 x 3 convolution), got observation_space shape "
                f"{observation_space.shape} with channels_last={channels_last}"
            )
        self.cnn = nn.Sequential(nn.Conv2d(n_channels, n_filters, kernel_size=3, stride=1), nn.ReLU(), nn.Flatten())
        n_flatten = n_filters * (height - 2) * (width - 2)
        self.linear = nn.Sequential(nn.Linear(n_flatten, features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """
        :param observations: Batch of images, ``(batch, H, W, C)`` (or ``(batch, C, H, W)``)
        :return: Features, ``(batch, features_dim)``
        """
        if self.channels_last:
            observations = observations.permute(0, 3, 1, 2)
        return self.linear(self.cnn(observations))


__all__ = ["MinAtarCNN"]
