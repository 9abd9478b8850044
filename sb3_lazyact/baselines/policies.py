"""Policies of TempoDQN: SB3's DQN Q-network plus a skip Q-network conditioned on the chosen action."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import DQNPolicy
from torch import nn
from torch.nn import functional as F

from sb3_lazyact.common.wrappers import composite_action_space


def check_skip_dim(skip_dim: Any) -> int:
    """
    Validate the ``skip_dim`` parameter (J, the number of skip lengths the skip Q-network chooses from).

    :param skip_dim: Value given by the user
    :return: The value as a Python ``int``
    :raises TypeError: if it is not an integer
    :raises ValueError: if it is smaller than 1
    """
    allowed = "an int >= 1 (the number of skip lengths j in {0, ..., skip_dim - 1}; 1 means no skipping)"
    if isinstance(skip_dim, bool) or not isinstance(skip_dim, (int, np.integer)):
        raise TypeError(f"skip_dim must be {allowed}, got {skip_dim!r} of type {type(skip_dim).__name__}")
    if int(skip_dim) < 1:
        raise ValueError(f"skip_dim must be {allowed}, got {skip_dim!r}")
    return int(skip_dim)


def check_discrete_action_space(action_space: spaces.Space, name: str = "action_space") -> spaces.Discrete:
    """
    TempoDQN picks one of ``n`` actions with a Q-network: only ``Discrete`` action spaces are supported.

    :param action_space: The env's action space
    :param name: How the caller calls it (for the error message)
    :return: The space
    :raises TypeError: for any other space
    :raises ValueError: for a ``Discrete`` space whose ``start`` is not 0
    """
    if not isinstance(action_space, spaces.Discrete):
        raise TypeError(
            f"{name} must be a gymnasium.spaces.Discrete (TempoDQN's Q-networks pick one of n actions), got {action_space!r}"
        )
    if int(action_space.start) != 0:
        raise ValueError(f"{name} must be a Discrete space starting at 0 (as for SB3's DQN), got {action_space!r}")
    return action_space


class SkipQNetwork(BaseModel):
    """
    Skip Q-network of TempoRL: ``Q(s, a, j)`` for the skip lengths ``j in {0, ..., J - 1}`` (the action ``a`` is
    then executed ``j + 1`` times). An MLP on ``[features(s), onehot(a)]`` with ``J`` outputs.

    :param observation_space: Observation space
    :param action_space: The env's (inner) ``Discrete`` action space
    :param features_extractor: Features extractor (possibly the behaviour Q-network's, shared)
    :param features_dim: Number of features
    :param skip_dim: J, the number of skip lengths
    :param net_arch: Hidden layers of the MLP
    :param activation_fn: Activation function
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    """

    action_space: spaces.Discrete

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        skip_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.net_arch = [64, 64] if net_arch is None else net_arch
        self.activation_fn = activation_fn
        self.features_dim = features_dim
        self.skip_dim = check_skip_dim(skip_dim)
        self.n_actions = int(action_space.n)
        self.skip_q_net = nn.Sequential(
            *create_mlp(self.features_dim + self.n_actions, self.skip_dim, self.net_arch, self.activation_fn)
        )

    def q_values_from_features(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        :param features: Output of the features extractor, shape ``(batch, features_dim)``
        :param actions: Behaviour actions (indices from 0), shape ``(batch,)`` or ``(batch, 1)``
        :return: ``Q(s, a, j)`` for every j, shape ``(batch, skip_dim)``
        """
        onehot = F.one_hot(actions.long().reshape(-1), self.n_actions).to(features.dtype)
        return self.skip_q_net(th.cat([features, onehot], dim=1))

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """
        :param obs: Observation
        :param actions: Behaviour actions the skip is chosen for
        :return: The skip Q-values ``Q(s, a, j)``, shape ``(batch, skip_dim)``
        """
        return self.q_values_from_features(self.extract_features(obs, self.features_extractor), actions)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                features_dim=self.features_dim,
                skip_dim=self.skip_dim,
                activation_fn=self.activation_fn,
                features_extractor=self.features_extractor,
            )
        )
        return data


class TempoDQNPolicy(DQNPolicy):
    """
    Policy of TempoDQN: SB3's DQN policy (behaviour Q-network and its target) plus a skip Q-network
    ``Q(s, a, j)`` conditioned on the behaviour action (TempoRL, Biedenkapp et al. 2021).

    It exposes the "lazy acting" interface of :class:`sb3_lazyact.LazyRunner`: ``action_space`` is the composite
    space ``MultiDiscrete([skip_dim, n])`` of :func:`sb3_lazyact.common.wrappers.composite_action_space` with
    ``max_skip = skip_dim - 1``, ``inner_action_space`` is the env's ``Discrete(n)``, and ``_predict`` returns
    flat actions ``[j, a]`` with ``a = argmax_a Q(s, a)`` and ``j = argmax_j Q(s, a, j)``.

    :param observation_space: Observation space
    :param action_space: The env's ``Discrete`` action space
    :param lr_schedule: Learning rate schedule (could be constant)
    :param skip_dim: J, the number of skip lengths (the action is repeated 1 to J times)
    :param net_arch: Hidden layers of the behaviour Q-network
    :param skip_net_arch: Hidden layers of the skip Q-network's MLP (default: ``net_arch``)
    :param share_features_extractor: The skip Q-network uses the behaviour Q-network's features extractor
        (TempoRL's weight-sharing variant; the skip loss then also trains it); False gives it its own. With
        ``MlpPolicy`` the extractor is a parameter-free ``Flatten``, so this only matters for ``CnnPolicy``
    :param activation_fn: Activation function
    :param features_extractor_class: Features extractor to use
    :param features_extractor_kwargs: Keyword arguments to pass to the features extractor
    :param normalize_images: Whether to normalize images or not, dividing by 255.0 (True by default)
    :param optimizer_class: The optimizer to use, ``th.optim.Adam`` by default (one optimizer over both networks)
    :param optimizer_kwargs: Additional keyword arguments, excluding the learning rate, to pass to the optimizer
    """

    skip_net: SkipQNetwork

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        skip_dim: int = 10,
        net_arch: list[int] | None = None,
        skip_net_arch: list[int] | None = None,
        share_features_extractor: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        # read by _build(), which DQNPolicy.__init__ calls
        self.inner_action_space = check_discrete_action_space(action_space)
        self.skip_dim = check_skip_dim(skip_dim)
        self.skip_net_arch = skip_net_arch
        self.share_features_extractor = bool(share_features_extractor)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )
        self.action_space = composite_action_space(action_space, self.max_skip)

    @property
    def max_skip(self) -> int:
        """K = J - 1, the largest skip length (the lazy-acting interface's name for it)."""
        return self.skip_dim - 1

    def _build(self, lr_schedule: Schedule) -> None:
        """
        Create the behaviour Q-network and its target (as DQN), the skip Q-network and one optimizer over both.

        :param lr_schedule: Learning rate schedule; ``lr_schedule(1)`` is the initial learning rate
        """
        self.q_net = self.make_q_net()
        self.q_net_target = self.make_q_net()
        self.q_net_target.load_state_dict(self.q_net.state_dict())
        self.q_net_target.set_training_mode(False)
        self.skip_net = self.make_skip_net()
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.trainable_parameters(),
            lr=lr_schedule(1),
            **self.optimizer_kwargs,
        )

    def make_skip_net(self) -> SkipQNetwork:
        """:return: The skip Q-network, on the behaviour Q-network's features extractor if shared"""
        shared = self.share_features_extractor
        features_extractor = self.q_net.features_extractor if shared else self.make_features_extractor()
        skip_net_arch = self.skip_net_arch if self.skip_net_arch is not None else self.net_arch
        return SkipQNetwork(
            self.observation_space,
            self.inner_action_space,
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            skip_dim=self.skip_dim,
            net_arch=list(skip_net_arch),
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
        ).to(self.device)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """:return: The parameters of both online networks, each once (a shared features extractor is not repeated)"""
        seen: set[int] = set()
        params = []
        for param in [*self.q_net.parameters(), *self.skip_net.parameters()]:
            if id(param) not in seen:
                seen.add(id(param))
                params.append(param)
        return params

    def skip_only_parameters(self) -> list[nn.Parameter]:
        """:return: The skip Q-network's parameters that the behaviour Q-network does not have"""
        shared = {id(param) for param in self.q_net.parameters()}
        return [param for param in self.skip_net.parameters() if id(param) not in shared]

    def q_values_and_features(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: Observation
        :return: The behaviour Q-values ``Q(s, .)`` and the features they were computed from
        """
        features = self.q_net.extract_features(obs, self.q_net.features_extractor)
        return self.q_net.q_net(features), features

    def skip_q_values(self, obs: PyTorchObs, actions: th.Tensor, q_features: th.Tensor | None = None) -> th.Tensor:
        """
        :param obs: Observation
        :param actions: Behaviour actions the skip lengths are for
        :param q_features: Features of the behaviour Q-network for ``obs``; reused (not recomputed) when the
            features extractor is shared
        :return: ``Q(s, a, j)`` for every j, shape ``(batch, skip_dim)``
        """
        if self.share_features_extractor and q_features is not None:
            return self.skip_net.q_values_from_features(q_features, actions)
        return self.skip_net(obs, actions)

    def _predict(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        """
        Greedy decision: ``a = argmax_a Q(s, a)``, then ``j = argmax_j Q(s, a, j)``.

        :param obs: Observation
        :param deterministic: Unused (greedy, as DQN's policy; exploration is the algorithm's)
        :return: Flat composite actions ``[j, a]``, shape ``(batch, 2)``
        """
        q_values, features = self.q_values_and_features(obs)
        actions = q_values.argmax(dim=1).reshape(-1)
        skips = self.skip_q_values(obs, actions, features).argmax(dim=1).reshape(-1)
        return th.stack([skips, actions], dim=1)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                action_space=self.inner_action_space,
                skip_dim=self.skip_dim,
                skip_net_arch=self.skip_net_arch,
                share_features_extractor=self.share_features_extractor,
            )
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        """
        Put the policy in either training or evaluation mode (batch normalisation, dropout).

        :param mode: if true, set to training mode, else set to evaluation mode
        """
        self.q_net.set_training_mode(mode)
        self.skip_net.set_training_mode(mode)
        self.training = mode


MlpPolicy = TempoDQNPolicy


class CnnPolicy(TempoDQNPolicy):
    """
    TempoDQN policy for images: :class:`TempoDQNPolicy` with SB3's ``NatureCNN`` features extractor, shared by
    the behaviour and the skip Q-networks by default (TempoRL's weight-sharing variant for Atari).

    :param observation_space: Observation space
    :param action_space: The env's ``Discrete`` action space
    :param lr_schedule: Learning rate schedule (could be constant)
    (the other parameters are those of :class:`TempoDQNPolicy`)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        skip_dim: int = 10,
        net_arch: list[int] | None = None,
        skip_net_arch: list[int] | None = None,
        share_features_extractor: bool = True,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            skip_dim=skip_dim,
            net_arch=net_arch,
            skip_net_arch=skip_net_arch,
            share_features_extractor=share_features_extractor,
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )


__all__ = ["CnnPolicy", "MlpPolicy", "SkipQNetwork", "TempoDQNPolicy", "check_skip_dim"]
