"""Actor-critic policy with a skip head, an action head conditioned on the skip, and reward / cost critics."""

from functools import partial
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_lazyact.common.distributions import (
    DETERMINISTIC_SKIP_RULES,
    MaskedSkipActionDistribution,
    SkipActionDistribution,
    deterministic_skip_length,
    make_inner_distribution,
    split_composite_space,
)
from sb3_lazyact.common.masks import masks_as_tensor


def no_skip_bias(max_skip: int, no_skip_prob: float) -> th.Tensor:
    """
    Bias of the skip head such that (with zero weights) ``P(k = 0) = no_skip_prob`` and the rest is uniform.

    :param max_skip: Largest skip length K
    :param no_skip_prob: Probability of ``k = 0``, in (0, 1)
    :return: Bias vector of length ``K + 1``
    """
    if not 0.0 < no_skip_prob < 1.0:
        raise ValueError(f"initial_no_skip_prob must be in (0, 1), got {no_skip_prob!r}")
    bias = th.zeros(max_skip + 1)
    if max_skip > 0:
        bias[0] = float(np.log(no_skip_prob * max_skip / (1.0 - no_skip_prob)))
    return bias


def skip_ratio_bias(max_skip: int, skip_ratio: float) -> th.Tensor:
    """
    Bias of the skip head such that (with zero weights) ``pi_k`` is the maximum-entropy distribution over
    ``{0..K}`` whose skip ratio ``E[k] / (E[k] + 1)`` is ``skip_ratio``: ``pi_k(k) ~ exp(lam * k)``, lam found by
    bisection (``E[k]`` increases with lam). A policy that starts there meets the target from its first rollout, and
    every skip length is sampled often enough for the Lagrangian advantage to reach it.

    :param max_skip: Largest skip length K (>= 1)
    :param skip_ratio: Skip ratio of the initial distribution, in ``(0, K / (K + 1))``
    :return: Bias vector of length ``K + 1``
    """
    ceiling = max_skip / (max_skip + 1)
    if max_skip < 1 or not 0.0 < skip_ratio < ceiling:
        raise ValueError(
            f"initial_skip_ratio must be in (0, max_skip / (max_skip + 1)) = (0, {ceiling:.4g}) for max_skip={max_skip}, "
            f"got {skip_ratio!r}"
        )
    target_mean = skip_ratio / (1.0 - skip_ratio)
    skip_values = np.arange(max_skip + 1, dtype=np.float64)

    def mean_skip(rate: float) -> float:
        weights = np.exp(rate * skip_values - np.max(rate * skip_values))
        return float((weights * skip_values).sum() / weights.sum())

    low, high = -50.0, 50.0
    for _ in range(200):
        middle = 0.5 * (low + high)
        if mean_skip(middle) < target_mean:
            low = middle
        else:
            high = middle
    return th.as_tensor(0.5 * (low + high) * skip_values, dtype=th.float32)


def check_sde_action(use_sde: bool, inner_action_space: spaces.Space) -> None:
    """
    :param use_sde: gSDE requested
    :param inner_action_space: The inner (flat) action space, from :func:`split_composite_space`
    :raises ValueError: naming ``use_sde`` and the space, for gSDE with a discrete inner action
    """
    if use_sde and not isinstance(inner_action_space, spaces.Box):
        raise ValueError(
            f"use_sde=True (gSDE) needs a continuous (Box) action, got use_sde=True with the inner action space "
            f"{inner_action_space}: leave use_sde=False for discrete actions"
        )


# P(k = 0) of the skip head at the start when no skipping is asked for (target 0)
UNCONSTRAINED_NO_SKIP_PROB = 0.99


# The policy arguments that set the skip head's start (default_skip_initialisation)
SKIP_INITIALISATION_KEYS = ("initial_no_skip_prob", "initial_skip_ratio")


def default_skip_initialisation(policy_kwargs: dict[str, Any] | None, target_skip_ratio: float) -> dict[str, Any]:
    """
    The skip head's default starting point, unless ``policy_kwargs`` has an ``initial_no_skip_prob`` or an
    ``initial_skip_ratio`` key (both set to None: SB3's orthogonal init, nearly uniform over k):

    - target above 0: ``initial_skip_ratio = target_skip_ratio``, the maximum-entropy ``pi_k`` with that skip
      ratio, so that the constraint holds from the first rollout and the multiplier only has to keep it there;
    - target 0: ``P(k = 0) = 0.99``, so that a policy asked for no skipping starts as a plain policy and skips only
      where its reward says so.

    :param policy_kwargs: The user's policy arguments (not modified)
    :param target_skip_ratio: eps
    :return: The policy arguments with the default added
    """
    policy_kwargs = dict(policy_kwargs or {})
    if not any(key in policy_kwargs for key in SKIP_INITIALISATION_KEYS):
        if target_skip_ratio > 0.0:
            policy_kwargs["initial_skip_ratio"] = float(target_skip_ratio)
        else:
            policy_kwargs["initial_no_skip_prob"] = UNCONSTRAINED_NO_SKIP_PROB
    return policy_kwargs


class LazyActorCriticPolicy(ActorCriticPolicy):
    """
    LazyAct policy: SB3's features extractor and MLP extractor, then

    - ``skip_net``: ``Linear(latent_pi -> K + 1)``, the skip-length logits (on detached latents by default,
      as the LazyAct authors do, so the skip head does not reshape the shared features);
    - ``action_net``: ``Linear(latent_pi + K + 1 -> action parameters)``, the action conditioned on
      ``onehot(k)``;
    - ``value_net`` (reward V) and ``cost_value_net`` (cost C), both ``Linear(latent_vf -> 1)``.

    The action space is the composite (flat) space of :class:`sb3_lazyact.LazyActWrapper`; K and the
    inner action space are read from it.

    :param observation_space: Observation space
    :param action_space: Composite action space
    :param lr_schedule: Learning rate schedule
    :param detach_skip_features: Stop the skip head's gradient at the actor latent
    :param initial_no_skip_prob: If set, initialise the skip head to choose ``k = 0`` with this probability
        (zero weights, biased logits); None keeps SB3's orthogonal init (nearly uniform over k, which
        already skips about ``K / 2 / (K / 2 + 1)`` of the states)
    :param initial_skip_ratio: If set (and ``initial_no_skip_prob`` is not), initialise the skip head to the
        maximum-entropy ``pi_k`` whose skip ratio is this value (zero weights, see :func:`skip_ratio_bias`);
        LazyPPO sets it to ``target_skip_ratio`` by default
    :param condition_action_on_skip: Feed ``onehot(k)`` to the action head (the LazyAct authors' design); False
        makes the action independent of k
    :param use_sde: gSDE (continuous actions only): the action's exploration noise is ``latent_pi @ W``, W an
        exploration matrix drawn at :meth:`reset_noise` (per env) and held between draws, as in SB3's
        ``ActorCriticPolicy``; the action head's mean still sees ``onehot(k)``, the noise and its scale (``log_std``,
        of shape ``(latent_dim_pi, action_dim)``) the actor latent only
    :param deterministic_skip: The skip length of the deterministic policy (``predict(deterministic=True)``, the
        deployment runner and the exported actor): ``"mode"`` (argmax of ``pi_k``), ``"sample"`` (drawn from
        ``pi_k``), ``"mean"`` (the expected skip length, rounded) or ``"median"`` (the median of ``pi_k``); the action
        is the mode given that k (see :func:`sb3_lazyact.common.distributions.deterministic_skip_length`)
    :param kwargs: The other arguments of SB3's ``ActorCriticPolicy``
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.Tanh,
        ortho_init: bool = True,
        use_sde: bool = False,
        log_std_init: float = 0.0,
        full_std: bool = True,
        use_expln: bool = False,
        squash_output: bool = False,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        share_features_extractor: bool = True,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        detach_skip_features: bool = True,
        initial_no_skip_prob: float | None = None,
        initial_skip_ratio: float | None = None,
        condition_action_on_skip: bool = True,
        deterministic_skip: str = "mean",
    ) -> None:
        if deterministic_skip not in DETERMINISTIC_SKIP_RULES:
            raise ValueError(f"deterministic_skip must be one of {DETERMINISTIC_SKIP_RULES}, got {deterministic_skip!r}")
        self.deterministic_skip = deterministic_skip
        self.max_skip, self.inner_action_space = split_composite_space(action_space)
        check_sde_action(use_sde, self.inner_action_space)
        if squash_output:
            raise ValueError("squash_output=True is not supported by LazyAct policies, got squash_output=True")
        self.detach_skip_features = detach_skip_features
        self.initial_no_skip_prob = initial_no_skip_prob
        self.condition_action_on_skip = condition_action_on_skip
        self.initial_skip_ratio = initial_skip_ratio
        if initial_no_skip_prob is not None and initial_skip_ratio is not None:
            raise ValueError(
                f"set initial_no_skip_prob or initial_skip_ratio, not both: got initial_no_skip_prob={initial_no_skip_prob!r} "
                f"and initial_skip_ratio={initial_skip_ratio!r}"
            )
        if initial_no_skip_prob is not None:
            no_skip_bias(self.max_skip, initial_no_skip_prob)  # validates early
        if initial_skip_ratio is not None:
            skip_ratio_bias(self.max_skip, initial_skip_ratio)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            ortho_init=ortho_init,
            use_sde=use_sde,
            log_std_init=log_std_init,
            full_std=full_std,
            use_expln=use_expln,
            squash_output=squash_output,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            share_features_extractor=share_features_extractor,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                share_features_extractor=self.share_features_extractor,
                normalize_images=self.normalize_images,
                detach_skip_features=self.detach_skip_features,
                initial_no_skip_prob=self.initial_no_skip_prob,
                initial_skip_ratio=self.initial_skip_ratio,
                condition_action_on_skip=self.condition_action_on_skip,
                deterministic_skip=self.deterministic_skip,
            )
        )
        return data

    def _build(self, lr_schedule: Schedule) -> None:
        """
        Create the networks and the optimizer.

        :param lr_schedule: Learning rate schedule
        """
        self._build_mlp_extractor()
        latent_dim_pi = self.mlp_extractor.latent_dim_pi
        n_skips = self.max_skip + 1
        action_input_dim = latent_dim_pi + (n_skips if self.condition_action_on_skip else 0)

        self.action_dist = make_inner_distribution(self.inner_action_space, self.dist_kwargs)  # dist_kwargs: None without gSDE
        self.skip_net = nn.Linear(latent_dim_pi, n_skips)
        self.log_std: nn.Parameter | None = None
        if isinstance(self.action_dist, StateDependentNoiseDistribution):
            # gSDE: the mean sees [latent, onehot(k)], the noise (and so the std) the actor latent alone, as in SB3
            self.action_net, self.log_std = self.action_dist.proba_distribution_net(
                latent_dim=action_input_dim, log_std_init=self.log_std_init, latent_sde_dim=latent_dim_pi
            )
        elif self.lazy_distribution_is_continuous:
            self.action_net, self.log_std = self.action_dist.proba_distribution_net(
                latent_dim=action_input_dim, log_std_init=self.log_std_init
            )
        else:
            self.action_net = self.action_dist.proba_distribution_net(latent_dim=action_input_dim)
        self.value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)
        self.cost_value_net = nn.Linear(self.mlp_extractor.latent_dim_vf, 1)

        if self.ortho_init:
            module_gains = {
                self.features_extractor: np.sqrt(2),
                self.mlp_extractor: np.sqrt(2),
                self.action_net: 0.01,
                self.skip_net: 0.01,
                self.value_net: 1,
                self.cost_value_net: 1,
            }
            if not self.share_features_extractor:
                del module_gains[self.features_extractor]
                module_gains[self.pi_features_extractor] = np.sqrt(2)
                module_gains[self.vf_features_extractor] = np.sqrt(2)
            for module, gain in module_gains.items():
                module.apply(partial(self.init_weights, gain=gain))
        initial_bias = None
        if self.initial_no_skip_prob is not None:
            initial_bias = no_skip_bias(self.max_skip, self.initial_no_skip_prob)
        elif self.initial_skip_ratio is not None:
            initial_bias = skip_ratio_bias(self.max_skip, self.initial_skip_ratio)
        if initial_bias is not None:
            with th.no_grad():
                self.skip_net.weight.zero_()
                self.skip_net.bias.copy_(initial_bias)

        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    @property
    def lazy_distribution_is_continuous(self) -> bool:
        """Whether the inner action is continuous (``Box``)."""
        return isinstance(self.inner_action_space, spaces.Box)

    def _latents(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return self.mlp_extractor.forward_actor(pi_features), self.mlp_extractor.forward_critic(vf_features)

    def _distribution_from_latent(self, latent_pi: th.Tensor, action_masks: Any = None) -> SkipActionDistribution:
        skip_input = latent_pi.detach() if self.detach_skip_features else latent_pi
        arguments = (
            self.max_skip,
            self.inner_action_space,
            self.action_net,
            self.log_std,
            self.condition_action_on_skip,
            self.deterministic_skip,
            self.action_dist if self.use_sde else None,
        )
        if action_masks is None:
            distribution = SkipActionDistribution(*arguments)
        else:
            masks = masks_as_tensor(action_masks, self.inner_action_space, latent_pi.shape[0], latent_pi.device)
            distribution = MaskedSkipActionDistribution(*arguments, masks=masks)
        return distribution.proba_distribution(self.skip_net(skip_input), latent_pi)

    def forward(  # type: ignore[override]
        self, obs: PyTorchObs, deterministic: bool = False, action_masks: Any = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        Forward pass in all the networks.

        :param obs: Observation
        :param deterministic: Whether to sample or use deterministic actions
        :param action_masks: Masks of the inner action, one row per observation (sb3-contrib's layout, see
            :mod:`sb3_lazyact.common.masks`); the skip length is not masked. None: no masking
        :return: flat actions ``[k, *a]``, reward values, cost values, ``log pi_k(k | s)``, ``log pi_a(a | s, k)``
        """
        return self.forward_with_deployed_skip(obs, deterministic, action_masks)[:5]  # type: ignore[return-value]

    def forward_with_deployed_skip(
        self, obs: PyTorchObs, deterministic: bool = False, action_masks: Any = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        :meth:`forward`, plus the skip length the deployed policy (``deterministic=True``, the policy's
        ``deterministic_skip`` rule) would take at each state, from the same forward pass.

        :return: The outputs of :meth:`forward` and the deployed skip lengths (int64, shape ``(batch,)``)
        """
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._distribution_from_latent(latent_pi, action_masks)
        actions = distribution.get_actions(deterministic=deterministic)
        skip_log_prob, action_log_prob = distribution.factored_log_prob(actions)
        deployed_skips = deterministic_skip_length(distribution.skip_distribution.distribution.logits, self.deterministic_skip)
        return (
            actions,
            self.value_net(latent_vf),
            self.cost_value_net(latent_vf),
            skip_log_prob,
            action_log_prob,
            deployed_skips,
        )

    def evaluate_actions(  # type: ignore[override]
        self, obs: PyTorchObs, actions: th.Tensor, action_masks: Any = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        Evaluate flat actions under the current policy.

        :param obs: Observation
        :param actions: Flat actions ``[k, *a]``
        :param action_masks: The masks the actions were chosen under (see :meth:`forward`), or None
        :return: reward values, cost values, ``log pi_k(k | s)``, ``log pi_a(a | s, k)``, skip entropy and
            action entropy (at the given k)
        """
        latent_pi, latent_vf = self._latents(obs)
        distribution = self._distribution_from_latent(latent_pi, action_masks)
        return (self.value_net(latent_vf), self.cost_value_net(latent_vf), *distribution.log_prob_and_entropy(actions))

    def get_distribution(self, obs: PyTorchObs, action_masks: Any = None) -> SkipActionDistribution:  # type: ignore[override]
        """
        :param obs: Observation
        :param action_masks: Masks of the inner action (see :meth:`forward`), or None
        :return: The joint skip/action distribution
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.pi_features_extractor)
        return self._distribution_from_latent(self.mlp_extractor.forward_actor(features), action_masks)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False, action_masks: Any = None) -> th.Tensor:
        return self.get_distribution(observation, action_masks).get_actions(deterministic=deterministic)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``, with sb3-contrib's ``action_masks`` (as ``MaskableActorCriticPolicy.predict``).

        :param observation: The observation(s)
        :param state: Unused (no recurrent state)
        :param episode_start: Unused
        :param deterministic: Mode instead of sampling
        :param action_masks: Masks of the inner action, one row per observation (``sum(nvec)`` booleans each, see
            :mod:`sb3_lazyact.common.masks`), or None; the skip length is not masked
        :return: Flat actions ``[k, *a]`` and the state
        """
        if action_masks is None:
            return super().predict(observation, state, episode_start, deterministic)
        self.set_training_mode(False)
        obs_tensor, vectorized_env = self.obs_to_tensor(observation)
        with th.no_grad():
            actions = self._predict(obs_tensor, deterministic=deterministic, action_masks=action_masks)
        flat_actions = actions.cpu().numpy().reshape((-1, *self.action_space.shape))  # type: ignore[misc]
        if not vectorized_env:
            flat_actions = flat_actions.squeeze(axis=0)
        return flat_actions, state

    def predict_cost_values(self, obs: PyTorchObs) -> th.Tensor:
        """
        :param obs: Observation
        :return: Estimated cost values C(s)
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        return self.cost_value_net(self.mlp_extractor.forward_critic(features))

    def predict_values_and_costs(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: Observation
        :return: Estimated reward values V(s) and cost values C(s)
        """
        features = super(ActorCriticPolicy, self).extract_features(obs, self.vf_features_extractor)
        latent_vf = self.mlp_extractor.forward_critic(features)
        return self.value_net(latent_vf), self.cost_value_net(latent_vf)


class LazyActorCriticCnnPolicy(LazyActorCriticPolicy):
    """:class:`LazyActorCriticPolicy` with SB3's ``NatureCNN`` features extractor by default."""

    def __init__(self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN, **kwargs: Any) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)


class LazyMultiInputActorCriticPolicy(LazyActorCriticPolicy):
    """:class:`LazyActorCriticPolicy` with SB3's ``CombinedExtractor`` (Dict observations) by default."""

    def __init__(
        self, *args: Any, features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor, **kwargs: Any
    ) -> None:
        super().__init__(*args, features_extractor_class=features_extractor_class, **kwargs)
