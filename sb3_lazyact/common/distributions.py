"""Joint distribution over the skip length k and the action a conditioned on it."""

import copy
from typing import Any

import torch as th
from gymnasium import spaces
from sb3_contrib.common.maskable.distributions import (
    MaskableCategoricalDistribution,
    MaskableDistribution,
    MaskableMultiCategoricalDistribution,
)
from stable_baselines3.common.distributions import (
    CategoricalDistribution,
    DiagGaussianDistribution,
    Distribution,
    MultiCategoricalDistribution,
    StateDependentNoiseDistribution,
)
from torch import nn


def split_composite_space(action_space: spaces.Space) -> tuple[int, spaces.Space]:
    """
    Recover the largest skip length K and the (flat) inner action space from a composite action space
    built by :func:`sb3_lazyact.common.wrappers.composite_action_space`.

    :param action_space: Composite action space (skip length first)
    :return: ``(max_skip, inner_space)``; the inner space is ``MultiDiscrete`` or ``Box``
    """
    if isinstance(action_space, spaces.MultiDiscrete) and action_space.nvec.ndim == 1 and len(action_space.nvec) >= 2:
        return int(action_space.nvec[0]) - 1, spaces.MultiDiscrete(action_space.nvec[1:])
    if isinstance(action_space, spaces.Box) and len(action_space.shape) == 1 and action_space.shape[0] >= 2:
        max_skip = float(action_space.high[0])
        if action_space.low[0] != 0.0 or not max_skip.is_integer():
            raise ValueError(f"not a LazyAct composite Box action space (skip coordinate bounds): {action_space}")
        return int(max_skip), spaces.Box(action_space.low[1:], action_space.high[1:], dtype=action_space.dtype)
    raise ValueError(
        f"not a LazyAct composite action space: {action_space}. Wrap the env with LazyActWrapper "
        "(or build it with sb3_lazyact.make_lazy_vec_env)"
    )


def make_inner_distribution(inner_space: spaces.Space, sde_kwargs: dict[str, Any] | None = None) -> Distribution:
    """
    SB3 distribution of the inner action.

    :param inner_space: Flat inner space from :func:`split_composite_space`
    :param sde_kwargs: For a ``Box`` inner space, the arguments of SB3's ``StateDependentNoiseDistribution`` (gSDE,
        the policy's ``dist_kwargs``); None: a ``DiagGaussianDistribution``
    :return: ``CategoricalDistribution``, ``MultiCategoricalDistribution``, ``DiagGaussianDistribution`` or
        ``StateDependentNoiseDistribution``
    """
    if isinstance(inner_space, spaces.MultiDiscrete):
        if len(inner_space.nvec) == 1:
            return CategoricalDistribution(int(inner_space.nvec[0]))
        return MultiCategoricalDistribution([int(n) for n in inner_space.nvec])
    assert isinstance(inner_space, spaces.Box)
    if sde_kwargs is not None:
        return StateDependentNoiseDistribution(int(inner_space.shape[0]), **sde_kwargs)
    return DiagGaussianDistribution(int(inner_space.shape[0]))


DETERMINISTIC_SKIP_RULES = ("mode", "mean", "median", "sample")


def deterministic_skip_length(skip_logits: th.Tensor, rule: str = "mode") -> th.Tensor:
    """
    The skip length a deployed policy (``deterministic=True``) takes from ``pi_k(. | s)``; its action is then the
    mode of ``pi_a(. | s, k)`` in every rule.

    - ``"mode"``: ``argmax_k pi_k(k | s)`` (SB3's deterministic action);
    - ``"mean"``: ``floor(E[k] + 1/2)``, the expected skip length rounded to the nearest integer;
    - ``"median"``: the smallest k with ``P(K <= k) >= 1/2``, the median of ``pi_k``. Like the mode it is a
      length the policy itself samples often (where ``pi_k`` is bimodal, hold long or act now, the mean falls
      in between, on a length it seldom samples), and like the mean it follows the whole distribution (a ``pi_k``
      whose single most likely length is 0 but which puts most of its mass on longer ones is deployed skipping);
    - ``"sample"``: k drawn from ``pi_k(. | s)`` (by the Gumbel-max trick, so that an exported actor samples with
      the same operators). The constraint binds the skip ratio of the *sampled* skip lengths, so this is the rule
      whose deployed skip ratio is the trained one in expectation; the mode and the mean deploy a different skip
      ratio whenever ``pi_k`` is spread (the mode of a ``pi_k`` that puts 0.4 on ``k = 0`` and spreads the rest
      skips nothing, its samples skip more than half of the states).

    :param skip_logits: Logits of ``pi_k``, shape ``(batch, K + 1)``
    :param rule: ``"mode"``, ``"mean"``, ``"median"`` or ``"sample"``
    :return: Skip lengths, int64 of shape ``(batch,)``
    """
    if rule == "mode":
        return th.argmax(skip_logits, dim=1)
    if rule == "mean":
        skip_values = th.arange(skip_logits.shape[1], device=skip_logits.device, dtype=skip_logits.dtype)
        expected = (th.softmax(skip_logits, dim=1) * skip_values).sum(dim=1)
        return th.floor(expected + 0.5).long()
    if rule == "median":
        # the first index whose cumulative probability reaches 1/2 (the last one always does: it is 1 up to rounding)
        reached = th.cumsum(th.softmax(skip_logits, dim=1), dim=1) >= 0.5
        return th.argmax(reached.to(th.int8), dim=1)
    if rule == "sample":
        uniform = th.rand_like(skip_logits).clamp(min=1e-20, max=1.0 - 1e-7)
        return th.argmax(skip_logits - th.log(-th.log(uniform)), dim=1)
    raise ValueError(f"deterministic_skip must be one of {DETERMINISTIC_SKIP_RULES}, got {rule!r}")


class SkipActionDistribution:
    """
    ``pi(k, a | s) = pi_k(k | s) * pi_a(a | s, k)``: a categorical skip length over ``{0..K}`` and an SB3
    action distribution whose parameters come from ``action_net([latent, onehot(k)])``.

    Actions are flat tensors ``[k, *a]`` (``long`` for discrete inner actions, ``float`` for ``Box``).

    :param max_skip: Largest skip length K
    :param inner_space: Flat inner action space
    :param action_net: Linear layer from ``latent_dim + K + 1`` to the action parameters
    :param log_std: Log standard deviation (``Box`` only)
    :param condition_on_skip: Feed ``onehot(k)`` to ``action_net``; if False, ``action_net`` takes the latent
        alone and the action does not depend on k
    :param deterministic_skip: The deterministic skip length (see :func:`deterministic_skip_length`)
    :param noise_distribution: gSDE: the policy's ``StateDependentNoiseDistribution``, whose exploration matrices
        (drawn by the policy's ``reset_noise``) the action distributions share; its noise is ``latent_pi @ W``
    """

    def __init__(
        self,
        max_skip: int,
        inner_space: spaces.Space,
        action_net: nn.Module,
        log_std: nn.Parameter | None = None,
        condition_on_skip: bool = True,
        deterministic_skip: str = "mode",
        noise_distribution: StateDependentNoiseDistribution | None = None,
    ) -> None:
        self.max_skip = max_skip
        self.deterministic_skip = deterministic_skip
        self.condition_on_skip = condition_on_skip
        self.inner_space = inner_space
        self.action_net = action_net
        self.log_std = log_std
        self.is_continuous = isinstance(inner_space, spaces.Box)
        self.noise_distribution = noise_distribution
        self.skip_distribution = CategoricalDistribution(max_skip + 1)
        self.latent_pi: th.Tensor | None = None
        self.skipping_off = False

    def proba_distribution(self, skip_logits: th.Tensor, latent_pi: th.Tensor) -> "SkipActionDistribution":
        """
        Set the parameters.

        :param skip_logits: Logits of the skip length, shape ``(batch, K + 1)``
        :param latent_pi: Actor latent, shape ``(batch, latent_dim)``
        :return: self
        """
        self.skip_distribution.proba_distribution(action_logits=skip_logits)
        self.latent_pi = latent_pi
        return self

    def without_skipping(self) -> "SkipActionDistribution":
        """
        Restrict the distribution to ``k = 0`` as the policy without skipping (``max_skip=0``) that has this one's
        weights computes it: ``pi_k`` becomes that policy's one-category distribution of ``k = 0``
        (log-probability 0, entropy 0, drawn as that policy draws it) and the action head takes
        ``[latent, onehot(0)]`` through its latent and ``k = 0`` weights alone, in that policy's shapes and so to
        the same floats (LazyMAPPO's pre-training, the MAPPO of the same seed to the last bit).

        :return: self
        """
        assert self.latent_pi is not None, "call proba_distribution() first"
        self.skipping_off = True
        self.skip_distribution = CategoricalDistribution(1)
        self.skip_distribution.proba_distribution(
            action_logits=th.zeros(len(self.latent_pi), 1, dtype=self.latent_pi.dtype, device=self.latent_pi.device)
        )
        return self

    def action_distribution(self, skips: th.Tensor) -> Distribution:
        """
        The action distribution conditioned on the skip lengths.

        :param skips: Skip lengths, shape ``(batch,)``, integer
        :return: A fresh SB3 distribution with its parameters set
        """
        params = self.action_parameters(skips)
        if self.noise_distribution is not None:
            # a shallow copy shares the exploration matrices the policy drew, and holds its own mean and std
            assert self.latent_pi is not None and self.log_std is not None
            return copy.copy(self.noise_distribution).proba_distribution(params, self.log_std, self.latent_pi)
        distribution = make_inner_distribution(self.inner_space)
        if self.is_continuous:
            return distribution.proba_distribution(params, self.log_std)
        return distribution.proba_distribution(action_logits=params)

    def action_parameters(self, skips: th.Tensor) -> th.Tensor:
        """
        The action head's output at the given skip lengths: ``action_net([latent, onehot(k)])``.

        :param skips: Skip lengths, shape ``(batch,)``, integer
        :return: Logits (discrete inner action) or means (``Box``)
        """
        assert self.latent_pi is not None, "call proba_distribution() first"
        if not self.condition_on_skip:
            return self.action_net(self.latent_pi)
        if self.skipping_off:
            # the latent and k = 0 weights alone (see without_skipping), as a contiguous copy: the gradient of a
            # strided view of the weight is summed in another order, and the floats would differ from that policy's
            one_hot = nn.functional.one_hot(skips.long(), 1).to(self.latent_pi.dtype)
            width = self.latent_pi.shape[1] + 1
            return nn.functional.linear(
                th.cat([self.latent_pi, one_hot], dim=1), self.action_net.weight[:, :width].contiguous(), self.action_net.bias
            )
        one_hot = nn.functional.one_hot(skips.long(), self.max_skip + 1).to(self.latent_pi.dtype)
        return self.action_net(th.cat([self.latent_pi, one_hot], dim=1))

    def split(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Split flat actions into skip lengths and inner actions in the form SB3's distributions expect.

        :param actions: Flat actions, shape ``(batch, 1 + action_dim)``
        :return: ``(skips, inner_actions)``
        """
        skips = th.round(actions[:, 0]).long()
        inner = actions[:, 1:]
        if not self.is_continuous:
            inner = inner.long()
            if len(self.inner_space.nvec) == 1:
                inner = inner[:, 0]
        return skips, inner

    def join(self, skips: th.Tensor, inner_actions: th.Tensor) -> th.Tensor:
        """
        Inverse of :meth:`split`.

        :param skips: Skip lengths, shape ``(batch,)``
        :param inner_actions: Inner actions as returned by the SB3 distribution
        :return: Flat actions
        """
        inner = inner_actions.reshape(len(skips), -1)
        return th.cat([skips.reshape(-1, 1).to(inner.dtype), inner], dim=1)

    def get_actions(self, deterministic: bool = False) -> th.Tensor:
        """
        Sample (or take the mode of) k, then a given k.

        :param deterministic: Mode instead of sampling
        :return: Flat actions
        """
        if deterministic and self.deterministic_skip != "mode":
            skips = deterministic_skip_length(self.skip_distribution.distribution.logits, self.deterministic_skip)
        else:
            skips = self.skip_distribution.get_actions(deterministic=deterministic)
        inner = self.action_distribution(skips).get_actions(deterministic=deterministic)
        return self.join(skips, inner)

    def factored_log_prob(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        The two factors of the joint log-probability.

        :param actions: Flat actions
        :return: ``log pi_k(k | s)`` and ``log pi_a(a | s, k)``
        """
        skips, inner = self.split(actions)
        return self.skip_distribution.log_prob(skips), self.action_distribution(skips).log_prob(inner)

    def log_prob_and_entropy(self, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """
        Both log-probability factors and both entropies, evaluated at the given skip lengths.

        :param actions: Flat actions
        :return: ``log pi_k(k | s)``, ``log pi_a(a | s, k)``, ``H(pi_k(. | s))`` and ``H(pi_a(. | s, k))``
        """
        skips, inner = self.split(actions)
        action_distribution = self.action_distribution(skips)
        return (
            self.skip_distribution.log_prob(skips),
            action_distribution.log_prob(inner),
            self.skip_distribution.entropy(),
            action_distribution.entropy(),
        )

    def log_prob(self, actions: th.Tensor) -> th.Tensor:
        """
        :param actions: Flat actions
        :return: Joint log-probability ``log pi_k(k | s) + log pi_a(a | s, k)``
        """
        skip_log_prob, action_log_prob = self.factored_log_prob(actions)
        return skip_log_prob + action_log_prob

    def entropy(self) -> th.Tensor:
        """
        Exact joint entropy ``H(k) + sum_k pi_k(k) H(a | k)``.

        :return: Entropy per batch element
        """
        skip_probs = self.skip_distribution.distribution.probs
        batch_size = skip_probs.shape[0]
        conditional = []
        for skip in range(self.max_skip + 1):
            skips = th.full((batch_size,), skip, dtype=th.long, device=skip_probs.device)
            conditional.append(self.action_distribution(skips).entropy())
        return self.skip_distribution.entropy() + (skip_probs * th.stack(conditional, dim=1)).sum(dim=1)

    def skip_mode(self) -> th.Tensor:
        """
        :return: The most likely skip length per batch element
        """
        return self.skip_distribution.mode()


def make_masked_inner_distribution(inner_space: spaces.Space) -> MaskableDistribution:
    """
    sb3-contrib's maskable distribution of a discrete inner action.

    :param inner_space: Flat inner space from :func:`split_composite_space` (``MultiDiscrete``)
    :return: ``MaskableCategoricalDistribution`` (one component) or ``MaskableMultiCategoricalDistribution``
    :raises ValueError: for a ``Box`` inner space (masks apply to discrete actions only)
    """
    if not isinstance(inner_space, spaces.MultiDiscrete):
        raise ValueError(
            f"action masks apply to discrete inner actions (Discrete, MultiDiscrete, MultiBinary), got {inner_space}"
        )
    if len(inner_space.nvec) == 1:
        return MaskableCategoricalDistribution(int(inner_space.nvec[0]))
    return MaskableMultiCategoricalDistribution([int(n) for n in inner_space.nvec])


class MaskedSkipActionDistribution(SkipActionDistribution):
    """
    :class:`SkipActionDistribution` whose action factor ``pi_a(a | s, k)`` gives zero probability to the actions
    the masks rule out (sb3-contrib's ``MaskableCategorical``: masked logits set to -1e8, masked entries left out of
    the entropy). The skip factor ``pi_k(k | s)`` is not masked.

    :param masks: Boolean masks of shape ``(batch, mask size)`` in sb3-contrib's layout for the inner action
        (``sum(nvec)`` entries, see :mod:`sb3_lazyact.common.masks`), or None for no masking
    (the other parameters are those of ``SkipActionDistribution``)
    """

    def __init__(self, *args: Any, masks: th.Tensor | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if masks is not None:
            make_masked_inner_distribution(self.inner_space)  # refuses a Box inner action
        self.masks = masks

    def action_distribution(self, skips: th.Tensor) -> Distribution:
        """
        The action distribution conditioned on the skip lengths, masked.

        :param skips: Skip lengths, shape ``(batch,)``, integer
        :return: An sb3-contrib maskable distribution with its parameters and masks set (an SB3 distribution
            when there are no masks)
        """
        if self.masks is None:
            return super().action_distribution(skips)
        distribution = make_masked_inner_distribution(self.inner_space)
        distribution.proba_distribution(action_logits=self.action_parameters(skips))
        distribution.apply_masking(self.masks)
        return distribution
