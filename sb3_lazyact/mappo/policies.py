"""Parameter-shared lazy actor and centralised critic (reward V and cost C) for LazyMAPPO."""

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_lazyact.common.distributions import (
    MaskedSkipActionDistribution,
    make_inner_distribution,
    split_composite_space,
)
from sb3_lazyact.common.policies import no_skip_bias
from sb3_lazyact.common.wrappers import composite_action_space


def _mlp(input_dim: int, net_arch: list[int], activation_fn: type[nn.Module]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    last = input_dim
    for width in net_arch:
        layers += [nn.Linear(last, width), activation_fn()]
        last = width
    return nn.Sequential(*layers), last


class LazyMAPPOPolicy(nn.Module):
    """
    MAPPO with LazyAct heads, shared by all agents.

    Actor (decentralised, on the agent's own observation): an MLP (``net_arch``, 64-64 by default), then as in
    :class:`sb3_lazyact.common.policies.LazyActorCriticPolicy` a skip head ``Linear(latent -> K + 1)`` on the
    detached latent and an action head ``Linear(latent + onehot(k) -> actions)``.

    Critic (centralised): an MLP of the same shape on the critic input

    ``[agent observation (obs_dim), global state (state_dim), fraction of agents skipping (1), onehot(agent)]``

    (the one-hot id, of size n_agents, only with ``use_agent_id``)

    (see :meth:`critic_input`), with a reward value head V and a cost value head C.

    :param obs_dim: Size of an agent's (flat) observation
    :param state_dim: Size of the global state
    :param n_agents: Number of possible agents
    :param action_space: The agents' (inner) action space: ``Discrete``, ``MultiDiscrete`` or ``Box``
    :param max_skip: K
    :param net_arch: Hidden layer widths of the actor and of the critic
    :param activation_fn: Activation function
    :param use_agent_id: Append the agent's one-hot id to the critic input
    :param ortho_init: Orthogonal initialisation (SB3's gains)
    :param log_std_init: Initial log standard deviation (``Box`` actions)
    :param initial_no_skip_prob: If set, the skip head starts choosing ``k = 0`` with this probability
    :param detach_skip_features: Stop the skip head's gradient at the actor latent
    """

    def __init__(
        self,
        obs_dim: int,
        state_dim: int,
        n_agents: int,
        action_space: spaces.Space,
        max_skip: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        use_agent_id: bool = False,
        ortho_init: bool = True,
        log_std_init: float = 0.0,
        initial_no_skip_prob: float | None = None,
        detach_skip_features: bool = True,
    ) -> None:
        super().__init__()
        net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.obs_dim = obs_dim
        self.state_dim = state_dim
        self.n_agents = n_agents
        self.raw_action_space = action_space
        self.max_skip = max_skip
        self.use_agent_id = use_agent_id
        self.detach_skip_features = detach_skip_features
        self.composite_space = composite_action_space(action_space, max_skip)
        _, self.inner_action_space = split_composite_space(self.composite_space)
        self.critic_dim = obs_dim + state_dim + 1 + (n_agents if use_agent_id else 0)

        self.actor, latent_pi = _mlp(obs_dim, net_arch, activation_fn)
        self.critic, latent_vf = _mlp(self.critic_dim, net_arch, activation_fn)
        n_skips = max_skip + 1
        inner_distribution = make_inner_distribution(self.inner_action_space)
        self.skip_net = nn.Linear(latent_pi, n_skips)
        self.log_std: nn.Parameter | None = None
        if isinstance(self.inner_action_space, spaces.Box):
            self.action_net, self.log_std = inner_distribution.proba_distribution_net(  # type: ignore[call-arg]
                latent_dim=latent_pi + n_skips, log_std_init=log_std_init
            )
        else:
            self.action_net = inner_distribution.proba_distribution_net(latent_dim=latent_pi + n_skips)  # type: ignore[call-arg]
        self.value_net = nn.Linear(latent_vf, 1)
        self.cost_value_net = nn.Linear(latent_vf, 1)
        if ortho_init:
            gains = {
                self.actor: np.sqrt(2),
                self.critic: np.sqrt(2),
                self.action_net: 0.01,
                self.skip_net: 0.01,
                self.value_net: 1.0,
                self.cost_value_net: 1.0,
            }
            for module, gain in gains.items():
                for layer in module.modules():
                    if isinstance(layer, nn.Linear):
                        nn.init.orthogonal_(layer.weight, gain=gain)
                        nn.init.zeros_(layer.bias)
        if initial_no_skip_prob is not None:
            with th.no_grad():
                self.skip_net.weight.zero_()
                self.skip_net.bias.copy_(no_skip_bias(max_skip, initial_no_skip_prob))

    def critic_input(
        self, observations: np.ndarray, states: np.ndarray, skipping_fractions: np.ndarray, agent_indices: np.ndarray
    ) -> np.ndarray:
        """
        Build the critic's input rows.

        :param observations: Agent observations, shape ``(batch, obs_dim)``
        :param states: Global states, shape ``(batch, state_dim)``
        :param skipping_fractions: Fraction of the env's possible agents whose action queue is non-empty, ``(batch,)``
        :param agent_indices: Index of each agent in ``possible_agents``, ``(batch,)``
        :return: ``[observation, state, fraction, onehot(agent)?]``, shape ``(batch, critic_dim)``
        """
        parts = [
            np.asarray(observations, dtype=np.float32).reshape(len(agent_indices), -1),
            np.asarray(states, dtype=np.float32).reshape(len(agent_indices), -1),
            np.asarray(skipping_fractions, dtype=np.float32).reshape(-1, 1),
        ]
        if self.use_agent_id:
            parts.append(np.eye(self.n_agents, dtype=np.float32)[np.asarray(agent_indices, dtype=np.int64)])
        return np.concatenate(parts, axis=1)

    def distribution(self, observations: th.Tensor, masks: th.Tensor | None = None) -> MaskedSkipActionDistribution:
        """
        :param observations: Agent observations, ``(batch, obs_dim)``
        :param masks: Optional action masks, ``(batch, n_actions)``
        :return: The joint skip / action distribution
        """
        latent_pi = self.actor(observations)
        skip_input = latent_pi.detach() if self.detach_skip_features else latent_pi
        distribution = MaskedSkipActionDistribution(
            self.max_skip, self.inner_action_space, self.action_net, self.log_std, True, masks=masks
        )
        distribution.proba_distribution(self.skip_net(skip_input), latent_pi)
        return distribution

    def act(
        self, observations: th.Tensor, masks: th.Tensor | None = None, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        One decision per row.

        :param observations: Agent observations
        :param masks: Optional action masks
        :param deterministic: Take the modes instead of sampling
        :return: Flat actions ``[k, *a]``, ``log pi_k(k | o)`` and ``log pi_a(a | o, k)``
        """
        distribution = self.distribution(observations, masks)
        actions = distribution.get_actions(deterministic=deterministic)
        skip_log_prob, action_log_prob = distribution.factored_log_prob(actions)
        return actions, skip_log_prob, action_log_prob

    def decide(self, observations: th.Tensor, masks: th.Tensor | None = None, deterministic: bool = True) -> th.Tensor:
        """
        The deployment forward: one decision per row, without the log-probabilities training needs.

        :param observations: Agent observations
        :param masks: Optional action masks
        :param deterministic: Take the modes instead of sampling
        :return: Flat actions ``[k, *a]``
        """
        return self.distribution(observations, masks).get_actions(deterministic=deterministic)

    def values(self, critic_inputs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        :param critic_inputs: Rows from :meth:`critic_input`
        :return: Reward values V (normalised if value normalisation is on) and cost values C, each ``(batch,)``
        """
        latent_vf = self.critic(critic_inputs)
        return self.value_net(latent_vf).flatten(), self.cost_value_net(latent_vf).flatten()

    def evaluate_actions(
        self, observations: th.Tensor, actions: th.Tensor, masks: th.Tensor | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        :param observations: Agent observations
        :param actions: Flat actions ``[k, *a]``
        :param masks: Optional action masks
        :return: ``log pi_k``, ``log pi_a``, skip entropy and action entropy (at the given k)
        """
        return self.distribution(observations, masks).log_prob_and_entropy(actions)
