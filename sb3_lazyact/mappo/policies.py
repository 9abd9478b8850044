"""Parameter-shared lazy actor and centralised critic (reward V and cost C) for LazyMAPPO, as SB3 policies."""

from functools import partial
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_lazyact.common.distributions import SkipActionDistribution, deterministic_skip_length
from sb3_lazyact.common.policies import LazyActorCriticPolicy

# Keys of the critic's observation (a Dict: gymnasium orders them by name, and so does the default extractor)
CRITIC_OBSERVATION_KEY = "observation"
CRITIC_STATE_KEY = "state"
CRITIC_SKIPPING_KEY = "skipping"
CRITIC_AGENT_ID_KEY = "agent_id"


def critic_observation_space(
    actor_space: spaces.Box, state_space: spaces.Box, n_agents: int, use_agent_id: bool
) -> spaces.Dict:
    """
    The centralised critic's observation space: the agent's own observation, the global state, the fraction of the
    env's agents that are skipping and (with ``use_agent_id``) the agent's one-hot id.

    :param actor_space: The actor's observation space (one agent)
    :param state_space: The global state's space (``env.state()``, or the agents' observations stacked)
    :param n_agents: Number of possible agents
    :param use_agent_id: Include the one-hot id
    :return: A ``Dict`` space with the keys ``observation``, ``state``, ``skipping`` (and ``agent_id``)
    """
    parts: dict[str, spaces.Space] = {
        CRITIC_OBSERVATION_KEY: actor_space,
        CRITIC_STATE_KEY: state_space,
        CRITIC_SKIPPING_KEY: spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32),
    }
    if use_agent_id:
        parts[CRITIC_AGENT_ID_KEY] = spaces.Box(0.0, 1.0, shape=(n_agents,), dtype=np.float32)
    return spaces.Dict(parts)


def _mlp(input_dim: int, layers: list[int], activation_fn: type[nn.Module]) -> tuple[nn.Sequential, int]:
    modules: list[nn.Module] = []
    last = input_dim
    for width in layers:
        modules += [nn.Linear(last, width), activation_fn()]
        last = width
    return nn.Sequential(*modules), last


class CentralisedMlpExtractor(nn.Module):
    """
    SB3's ``MlpExtractor`` with the actor and the critic on different inputs: ``policy_net`` on the actor's
    features (the agent's observation), ``value_net`` on the critic's features (its global view).

    :param actor_features_dim: Size of the actor's features
    :param critic_features_dim: Size of the critic's features
    :param net_arch: Hidden layer widths, a list (the same for both) or ``dict(pi=[...], vf=[...])``, as in SB3
    :param activation_fn: Activation function
    """

    def __init__(
        self,
        actor_features_dim: int,
        critic_features_dim: int,
        net_arch: list[int] | dict[str, list[int]],
        activation_fn: type[nn.Module],
    ) -> None:
        super().__init__()
        if isinstance(net_arch, dict):
            unknown = set(net_arch) - {"pi", "vf"}
            if unknown:
                raise ValueError(f"net_arch as a dict takes the keys 'pi' and 'vf', got net_arch={net_arch!r}")
            pi_layers, vf_layers = list(net_arch.get("pi", [])), list(net_arch.get("vf", []))
        else:
            pi_layers = vf_layers = list(net_arch)
        self.policy_net, self.latent_dim_pi = _mlp(actor_features_dim, pi_layers, activation_fn)
        self.value_net, self.latent_dim_vf = _mlp(critic_features_dim, vf_layers, activation_fn)

    def forward(self, actor_features: th.Tensor, critic_features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        :param actor_features: The actor's features
        :param critic_features: The critic's features
        :return: The actor's and the critic's latents
        """
        return self.forward_actor(actor_features), self.forward_critic(critic_features)

    def forward_actor(self, features: th.Tensor) -> th.Tensor:
        """
        :param features: The actor's features
        :return: The actor's latent
        """
        return self.policy_net(features)

    def forward_critic(self, features: th.Tensor) -> th.Tensor:
        """
        :param features: The critic's features
        :return: The critic's latent
        """
        return self.value_net(features)


class LazyMAPPOPolicy(LazyActorCriticPolicy):
    """
    MAPPO with LazyAct heads, shared by all agents: a :class:`sb3_lazyact.common.policies.LazyActorCriticPolicy`
    whose actor (SB3 features extractor, ``mlp_extractor.policy_net``, skip head, action head conditioned on k) sees
    the agent's own observation and whose critic is centralised.

    Critic: its own features extractor (``critic_features_extractor_class``, SB3's ``CombinedExtractor`` by
    default: images through a ``NatureCNN``, vectors flattened) on the critic's ``Dict`` observation
    (see :func:`critic_observation_space`): ``agent_id`` (one-hot, with ``use_agent_id``), ``observation`` (the
    agent's), ``skipping`` (the fraction of the env's agents whose action queue is non-empty) and ``state``
    (the global state), then ``mlp_extractor.value_net`` and the reward value head V and the cost value head C.

    ``net_arch``, ``activation_fn``, ``features_extractor_class`` and the other arguments are SB3's (``net_arch``:
    a list for both the actor and the critic, or ``dict(pi=[...], vf=[...])``). The actor's features extractor is
    its own (``share_features_extractor`` must stay True: the critic has a separate one anyway).

    :param observation_space: The actor's observation space (one agent's observation)
    :param action_space: The composite action space ``[k, *a]`` (see
        :func:`sb3_lazyact.common.wrappers.composite_action_space`)
    :param lr_schedule: Learning rate schedule
    :param critic_observation_space: The critic's observation space (:func:`critic_observation_space`)
    :param critic_features_extractor_class: Features extractor of the critic
    :param critic_features_extractor_kwargs: Its keyword arguments (for ``CombinedExtractor``, ``normalized_image``
        defaults to ``not normalize_images``)
    :param deterministic_skip: The deployed skip rule (see :class:`LazyActorCriticPolicy`)
    :param kwargs: The other arguments of :class:`LazyActorCriticPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        critic_observation_space: spaces.Dict | None = None,
        critic_features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        critic_features_extractor_kwargs: dict[str, Any] | None = None,
        deterministic_skip: str = "mean",
        share_features_extractor: bool = True,
        **kwargs: Any,
    ) -> None:
        if not isinstance(critic_observation_space, spaces.Dict):
            raise TypeError(
                "critic_observation_space must be the critic's Dict space (sb3_lazyact.mappo.policies."
                f"critic_observation_space(...); LazyMAPPO builds it), got {critic_observation_space!r}"
            )
        if not share_features_extractor:
            raise ValueError(
                "share_features_extractor=False does not apply to LazyMAPPO policies: the centralised critic always has "
                "its own features extractor (set it with critic_features_extractor_class), got share_features_extractor=False"
            )
        self.critic_observation_space = critic_observation_space
        self.critic_features_extractor_class = critic_features_extractor_class
        self.critic_features_extractor_kwargs = dict(critic_features_extractor_kwargs or {})
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            deterministic_skip=deterministic_skip,
            share_features_extractor=True,
            **kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            critic_observation_space=self.critic_observation_space,
            critic_features_extractor_class=self.critic_features_extractor_class,
            critic_features_extractor_kwargs=self.critic_features_extractor_kwargs,
        )
        return data

    def _build_mlp_extractor(self) -> None:
        # Called by LazyActorCriticPolicy._build before the heads and the optimiser: the critic's extractor first
        extractor_kwargs = dict(self.critic_features_extractor_kwargs)
        if issubclass(self.critic_features_extractor_class, CombinedExtractor):
            extractor_kwargs.setdefault("normalized_image", not self.normalize_images)
        self.critic_features_extractor = self.critic_features_extractor_class(
            self.critic_observation_space, **extractor_kwargs
        )
        self.mlp_extractor = CentralisedMlpExtractor(  # type: ignore[assignment]
            self.features_dim,
            self.critic_features_extractor.features_dim,
            self.net_arch,
            self.activation_fn,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        if self.ortho_init:
            self.critic_features_extractor.apply(partial(self.init_weights, gain=np.sqrt(2)))

    def load_mappo_weights(self, mappo_policy: "LazyMAPPOPolicy") -> None:
        """
        Take the weights of a policy without skipping (``max_skip=0``, a MAPPO's), so that this one acts as it did
        whatever k it chooses: the actor's and the critic's features extractors and MLPs and the reward and cost
        value heads are copied, and the action head with its weight on ``onehot(k = 0)`` copied to every k. The skip
        head keeps its own weights.

        :param mappo_policy: The policy to take the weights of
        """
        if mappo_policy.max_skip != 0:
            raise ValueError(
                f"mappo_policy must be a policy without skipping (max_skip=0), got max_skip={mappo_policy.max_skip}"
            )
        with th.no_grad():
            for name in ("features_extractor", "critic_features_extractor", "mlp_extractor", "value_net", "cost_value_net"):
                getattr(self, name).load_state_dict(getattr(mappo_policy, name).state_dict())
            latent_dim = mappo_policy.action_net.in_features - 1
            self.action_net.weight[:, :latent_dim] = mappo_policy.action_net.weight[:, :latent_dim]
            self.action_net.weight[:, latent_dim:] = mappo_policy.action_net.weight[:, latent_dim:]  # broadcast k = 0
            self.action_net.bias.copy_(mappo_policy.action_net.bias)
            if mappo_policy.log_std is not None and self.log_std is not None:
                self.log_std.copy_(mappo_policy.log_std)

    # ------------------------------------------------------------------ actor
    def distribution(self, observations: th.Tensor, masks: Any = None) -> SkipActionDistribution:
        """
        :param observations: Agent observations, ``(batch, *observation_space.shape)``
        :param masks: Optional action masks, ``(batch, n_actions)`` booleans
        :return: The joint skip / action distribution
        """
        return self.get_distribution(observations, action_masks=masks)

    def act(
        self, observations: th.Tensor, masks: Any = None, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        One decision per row.

        :param observations: Agent observations
        :param masks: Optional action masks
        :param deterministic: Take the modes (the ``deterministic_skip`` rule for k) instead of sampling
        :return: Flat actions ``[k, *a]``, ``log pi_k(k | o)`` and ``log pi_a(a | o, k)``
        """
        return self.act_with_deployed_skip(observations, masks, deterministic)[:3]  # type: ignore[return-value]

    def act_with_deployed_skip(
        self, observations: th.Tensor, masks: Any = None, deterministic: bool = False, skip_nothing: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        :meth:`act`, plus the skip length the deployed policy (``deterministic=True``, the ``deterministic_skip``
        rule) would take at each state, from the same forward pass (what the multiplier measures with
        ``alpha_measure="deployed"``).

        :param skip_nothing: Take ``k = 0`` at every row instead of choosing k, and the action given it, as the
            policy without skipping that has these weights does
            (:meth:`~sb3_lazyact.common.distributions.SkipActionDistribution.without_skipping`: the unconstrained
            pre-training of :class:`sb3_lazyact.LazyMAPPO`, the MAPPO of its seed to the last bit)
        :return: The outputs of :meth:`act` and the deployed skip lengths (int64, shape ``(batch,)``)
        """
        distribution = self.distribution(observations, masks)
        if skip_nothing:
            distribution.without_skipping()
        actions = distribution.get_actions(deterministic=deterministic)
        skip_log_prob, action_log_prob = distribution.factored_log_prob(actions)
        deployed_skips = deterministic_skip_length(distribution.skip_distribution.distribution.logits, self.deterministic_skip)
        return actions, skip_log_prob, action_log_prob, deployed_skips

    def forward(  # type: ignore[override]
        self, obs: PyTorchObs, deterministic: bool = False, action_masks: Any = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        The actor's forward (the critic needs the critic observation: see :meth:`values`).

        :param obs: Agent observations
        :param deterministic: Take the modes instead of sampling
        :param action_masks: Optional action masks
        :return: See :meth:`act`
        """
        return self.act(obs, action_masks, deterministic)  # type: ignore[arg-type]

    def decide(self, observations: th.Tensor, masks: Any = None, deterministic: bool = True) -> th.Tensor:
        """
        The deployment forward: one decision per row, without the log-probabilities training needs.

        :param observations: Agent observations
        :param masks: Optional action masks
        :param deterministic: Take the modes instead of sampling
        :return: Flat actions ``[k, *a]``
        """
        return self.distribution(observations, masks).get_actions(deterministic=deterministic)

    def evaluate_actions(  # type: ignore[override]
        self, obs: PyTorchObs, actions: th.Tensor, action_masks: Any = None, skip_nothing: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        :param obs: Agent observations
        :param actions: Flat actions ``[k, *a]``
        :param action_masks: The masks the actions were chosen under, or None
        :param skip_nothing: Evaluate them as the policy without skipping that has these weights (the actions of
            :meth:`act_with_deployed_skip` with ``skip_nothing=True``): ``log pi_k`` and the skip entropy are 0
        :return: ``log pi_k``, ``log pi_a``, skip entropy and action entropy (at the given k); the critic's values
            come from :meth:`values`
        """
        distribution = self.distribution(obs, action_masks)
        if skip_nothing:
            distribution.without_skipping()
        return distribution.log_prob_and_entropy(actions)

    # ------------------------------------------------------------------ critic
    def critic_latent(self, critic_observations: dict[str, th.Tensor]) -> th.Tensor:
        """
        :param critic_observations: Critic observations (see :meth:`critic_observation`), as tensors
        :return: The critic's latent
        """
        preprocessed = preprocess_obs(critic_observations, self.critic_observation_space, self.normalize_images)
        return self.mlp_extractor.forward_critic(self.critic_features_extractor(preprocessed))

    def values(self, critic_observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        """
        :param critic_observations: Critic observations, as tensors
        :return: Reward values V (normalised if value normalisation is on) and cost values C, each ``(batch,)``
        """
        latent_vf = self.critic_latent(critic_observations)
        return self.value_net(latent_vf).flatten(), self.cost_value_net(latent_vf).flatten()

    def predict_values(self, obs: PyTorchObs) -> th.Tensor:  # type: ignore[override]
        """
        :param obs: Critic observations (not the actor's: the critic is centralised)
        :return: V, shape ``(batch, 1)``
        """
        return self.value_net(self.critic_latent(obs))  # type: ignore[arg-type]

    def predict_cost_values(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: Critic observations
        :return: C, shape ``(batch, 1)``
        """
        return self.cost_value_net(self.critic_latent(obs))  # type: ignore[arg-type]

    def predict_values_and_costs(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: Critic observations
        :return: V and C, each ``(batch, 1)``
        """
        latent_vf = self.critic_latent(obs)  # type: ignore[arg-type]
        return self.value_net(latent_vf), self.cost_value_net(latent_vf)

    def critic_observation(
        self, observations: np.ndarray, states: np.ndarray, skipping_fractions: np.ndarray, agent_indices: np.ndarray
    ) -> dict[str, np.ndarray]:
        """
        Build the critic's observations.

        :param observations: Agent observations, ``(batch, *observation_space.shape)``
        :param states: Global states, ``(batch, *state_shape)``
        :param skipping_fractions: Fraction of the env's possible agents whose action queue is non-empty, ``(batch,)``
        :param agent_indices: Index of each agent in ``possible_agents``, ``(batch,)``
        :return: The batch as a dict (the keys of :attr:`critic_observation_space`)
        """
        batch = len(agent_indices)
        result = {
            CRITIC_OBSERVATION_KEY: np.asarray(observations),
            CRITIC_STATE_KEY: np.asarray(states),
            CRITIC_SKIPPING_KEY: np.asarray(skipping_fractions, dtype=np.float32).reshape(batch, 1),
        }
        if CRITIC_AGENT_ID_KEY in self.critic_observation_space.spaces:
            n_agents = self.critic_observation_space[CRITIC_AGENT_ID_KEY].shape[0]
            result[CRITIC_AGENT_ID_KEY] = np.eye(n_agents, dtype=np.float32)[np.asarray(agent_indices, dtype=np.int64)]
        return result


class LazyMAPPOCnnPolicy(LazyMAPPOPolicy):
    """:class:`LazyMAPPOPolicy` with SB3's ``NatureCNN`` as the actor's features extractor by default (the critic's
    ``CombinedExtractor`` puts a ``NatureCNN`` on each image it sees)."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


MlpPolicy = LazyMAPPOPolicy
CnnPolicy = LazyMAPPOCnnPolicy

__all__ = [
    "CentralisedMlpExtractor",
    "CnnPolicy",
    "LazyMAPPOCnnPolicy",
    "LazyMAPPOPolicy",
    "MlpPolicy",
    "critic_observation_space",
]
