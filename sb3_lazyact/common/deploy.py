"""
Deployment helpers: an int8 copy of the acting network, and export of the deterministic lazy actor to ONNX or
TorchScript.
"""

import warnings
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from torch import nn

from sb3_lazyact.common.distributions import deterministic_skip_length
from sb3_lazyact.common.policies import LazyActorCriticPolicy

EXPORT_FORMATS = ("onnx", "torchscript")
# The logit sb3-contrib's MaskableCategorical gives a masked-out choice
MASKED_LOGIT = -1e8
QUANTIZED_DTYPES = (th.qint8, th.float16)


def _actor_critic_policy(model: BaseAlgorithm | ActorCriticPolicy) -> ActorCriticPolicy:
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, ActorCriticPolicy):
        raise TypeError(f"model must be a LazyPPO or PPO model (or an actor-critic policy), got {type(model).__name__}")
    return policy


def clone_policy(policy: ActorCriticPolicy) -> ActorCriticPolicy:
    """
    A fresh copy of a policy on the CPU, rebuilt from its constructor parameters and state dict (as SB3 loads a
    policy). ``copy.deepcopy`` fails on a policy that has just been trained: SB3's distribution objects keep the
    last forward's tensors, which are not graph leaves.

    :param policy: The policy
    :return: The copy, in evaluation mode
    """
    clone = type(policy)(**policy._get_constructor_parameters())
    clone.load_state_dict(policy.state_dict())
    clone = clone.to("cpu")
    clone.set_training_mode(False)
    return clone


def quantize_acting_policy(model: BaseAlgorithm | ActorCriticPolicy, dtype: th.dtype = th.qint8) -> ActorCriticPolicy:
    """
    A copy of the policy whose ``nn.Linear`` layers are dynamically quantised
    (``torch.ao.quantization.quantize_dynamic``: int8 weights, activations quantised on the fly per call).
    Convolutions and everything else stay in float32. The copy lives on the CPU (quantised kernels are CPU
    only), is in evaluation mode and is meant for acting only: pass it as ``acting_policy=`` of
    :class:`sb3_lazyact.LazyRunner` or :func:`sb3_lazyact.evaluate_lazy_policy` (or use
    ``evaluate_lazy_policy(..., quantize=True)``). The original policy is left untouched.

    ``torch.utils.flop_counter`` does not count quantised linear kernels, so count FLOPs on the float model.
    ``torch.ao.quantization`` is deprecated in favour of torchao; its deprecation warnings are silenced here.

    :param model: A LazyPPO or PPO model, or its policy
    :param dtype: ``torch.qint8`` (default) or ``torch.float16`` weights
    :return: The quantised copy of the policy
    """
    return quantize_linear_layers(clone_policy(_actor_critic_policy(model)), dtype)


def quantize_linear_layers(policy: ActorCriticPolicy, dtype: th.dtype = th.qint8) -> ActorCriticPolicy:
    """
    Quantise a policy's ``nn.Linear`` layers dynamically, in place (see :func:`quantize_acting_policy`, which does it
    on a copy); the deprecation warnings of ``torch.ao.quantization`` are silenced.

    :param policy: A policy on the CPU, used for acting only from now on
    :param dtype: ``torch.qint8`` or ``torch.float16`` weights
    :return: The same policy, quantised
    """
    if dtype not in QUANTIZED_DTYPES:
        raise ValueError(f"dtype must be one of {QUANTIZED_DTYPES}, got {dtype!r}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*quantize_per_tensor.*", category=UserWarning)
        from torch.ao.quantization import quantize_dynamic

        quantize_dynamic(policy, {nn.Linear}, dtype=dtype, inplace=True)
    return policy


class ObservationPreprocessor(nn.Module):
    """
    SB3's ``preprocess_obs`` as a module that ONNX and TorchScript can export: ``Box`` observations are cast
    to float (and divided by 255 for image spaces when the policy normalises images), ``Discrete`` and
    ``MultiDiscrete`` ones are one-hot encoded, ``MultiBinary`` ones are cast to float.

    :param observation_space: The policy's observation space
    :param normalize_images: The policy's ``normalize_images``
    :param transpose_image: Take images channel-last ``(H, W, C)`` and move the channels first, as SB3's
        ``VecTransposeImage`` did during training (the policy's space is then channel-first)
    """

    def __init__(self, observation_space: spaces.Space, normalize_images: bool = True, transpose_image: bool = False) -> None:
        super().__init__()
        supported = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)
        if not isinstance(observation_space, supported):
            raise ValueError(
                f"export supports Box (including images), Discrete, MultiDiscrete and MultiBinary observation spaces, "
                f"got observation_space={observation_space}"
            )
        if transpose_image and not (
            is_image_space(observation_space, check_channels=False) and is_image_space_channels_first(observation_space)
        ):
            raise ValueError(
                "transpose_image=True needs a channel-first image observation space (uint8 Box (C, H, W) in [0, 255], "
                f"as SB3 builds it with VecTransposeImage), got observation_space={observation_space}"
            )
        if isinstance(observation_space, spaces.MultiDiscrete) and observation_space.nvec.ndim != 1:
            raise ValueError(f"export supports 1-d MultiDiscrete observation spaces only, got {observation_space}")
        self.kind = type(observation_space).__name__
        self.scale = bool(isinstance(observation_space, spaces.Box) and normalize_images and is_image_space(observation_space))
        self.transpose_image = transpose_image
        self.nvec: list[int] = []
        if isinstance(observation_space, spaces.Discrete):
            self.nvec = [int(observation_space.n)]
        elif isinstance(observation_space, spaces.MultiDiscrete):
            self.nvec = [int(n) for n in observation_space.nvec]
        for index, n in enumerate(self.nvec):
            self.register_buffer(f"classes_{index}", th.arange(n), persistent=False)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: Batch of observations
        :return: The network input, float32
        """
        if self.kind == "Discrete":
            return (obs.long().reshape(-1, 1) == self.classes_0).to(th.float32)
        if self.kind == "MultiDiscrete":
            columns = obs.long().reshape(obs.shape[0], -1)
            one_hots = [
                (columns[:, index : index + 1] == getattr(self, f"classes_{index}")).to(th.float32)
                for index in range(len(self.nvec))
            ]
            return th.cat(one_hots, dim=1)
        if self.transpose_image:
            obs = obs.permute(0, 3, 1, 2)
        features = obs.to(th.float32)
        return features / 255.0 if self.scale else features


def _categorical_mode(logits: th.Tensor) -> th.Tensor:
    # SB3's CategoricalDistribution.mode() takes the argmax of the probabilities softmax(logits - logsumexp); the
    # argmax of the logits is the same index unless two probabilities round to the same float (an exact tie)
    return th.argmax(logits, dim=1)


class DeterministicLazyActor(nn.Module):
    """
    The deterministic acting path of a LazyAct policy as one plain module: observation preprocessing, the
    features extractor (the actor's one when it is not shared), the actor branch of the MLP extractor, the skip
    head (``k`` = its mode, the rounded expected skip length for ``deterministic_skip="mean"``, the median of
    ``pi_k`` for ``"median"``, a draw from ``pi_k`` for ``"sample"``) and the
    action head at that k (its mode: per categorical, or the mean for ``Box``,
    clipped to the action bounds as ``predict`` does). No SB3 distribution objects are built.

    ``forward(obs)`` returns ``(k, action)``: ``k`` int64 of shape ``(batch,)``; ``action`` int64 of shape
    ``(batch,)`` for a ``Discrete`` inner action, ``(batch, n)`` for ``MultiDiscrete`` / ``MultiBinary``, float32
    ``(batch, d)`` for ``Box``. Discrete actions are 0-based like the flat actions of ``predict`` (add the env's
    ``start`` if it has one). It gives the same ``(k, a)`` as ``model.predict(obs, deterministic=True)``, except
    where two probabilities round to the same float (SB3 then picks the lower index, this module the larger logit).

    :param policy: A LazyAct policy (its modules are shared, not copied: see :func:`build_lazy_actor` for a copy)
    :param transpose_image: See :class:`ObservationPreprocessor`
    """

    def __init__(self, policy: LazyActorCriticPolicy, transpose_image: bool = False) -> None:
        super().__init__()
        if not isinstance(policy, LazyActorCriticPolicy):
            raise TypeError(f"policy must be a LazyActorCriticPolicy (a LazyPPO model's policy), got {type(policy).__name__}")
        if policy.squash_output:
            raise ValueError("policies with squash_output=True are not supported by the deterministic actor")
        self.preprocess = ObservationPreprocessor(policy.observation_space, policy.normalize_images, transpose_image)
        self.features_extractor = policy.pi_features_extractor
        self.policy_net = policy.mlp_extractor.policy_net
        self.skip_net = policy.skip_net
        self.action_net = policy.action_net
        self.condition_on_skip = bool(policy.condition_action_on_skip)
        self.deterministic_skip = getattr(policy, "deterministic_skip", "mode")
        self.register_buffer("skip_values", th.arange(policy.max_skip + 1), persistent=False)
        inner = policy.inner_action_space
        self.is_continuous = isinstance(inner, spaces.Box)
        self.action_dims: list[int] = [] if self.is_continuous else [int(n) for n in inner.nvec]
        if self.is_continuous:
            self.register_buffer("action_low", th.as_tensor(inner.low, dtype=th.float32), persistent=False)
            self.register_buffer("action_high", th.as_tensor(inner.high, dtype=th.float32), persistent=False)

    def forward(self, obs: th.Tensor, action_masks: th.Tensor | None = None) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: Batch of observations, in the layout of the policy's observation space (or channel-last
            images with ``transpose_image=True``)
        :param action_masks: Boolean masks of the (discrete) inner action, ``(batch, sum(nvec))`` in sb3-contrib's
            layout: the action is the mode among the allowed choices, as ``predict(obs, action_masks=...)`` gives it;
            the skip length is not masked. None: no masking
        :return: ``(k, action)``
        """
        latent = self.policy_net(self.features_extractor(self.preprocess(obs)))
        skip_logits = self.skip_net(latent)
        if self.deterministic_skip != "mode":
            skip = deterministic_skip_length(skip_logits, self.deterministic_skip)
        else:
            skip = _categorical_mode(skip_logits)
        if self.condition_on_skip:
            one_hot = (skip.unsqueeze(1) == self.skip_values).to(latent.dtype)
            params = self.action_net(th.cat([latent, one_hot], dim=1))
        else:
            params = self.action_net(latent)
        if action_masks is not None:
            params = th.where(action_masks, params, th.full_like(params, MASKED_LOGIT))
        if self.is_continuous:
            return skip, th.maximum(th.minimum(params, self.action_high), self.action_low)
        if len(self.action_dims) == 1:
            return skip, _categorical_mode(params)
        modes = [_categorical_mode(logits) for logits in th.split(params, self.action_dims, dim=1)]
        return skip, th.stack(modes, dim=1)


class DeterministicActor(nn.Module):
    """
    The deterministic acting path of a plain SB3 actor-critic policy (PPO) as one plain module, the counterpart
    of :class:`DeterministicLazyActor` used to time both the same way: preprocessing, features extractor, actor
    MLP, action head and the mode of the action distribution (clipped to the bounds for ``Box``).

    ``forward(obs)`` returns the actions as ``policy._predict(obs, deterministic=True)`` does (``Box`` actions
    clipped as ``predict`` clips them).

    :param policy: An SB3 ``ActorCriticPolicy`` (its modules are shared, not copied)
    :param transpose_image: See :class:`ObservationPreprocessor`
    """

    def __init__(self, policy: ActorCriticPolicy, transpose_image: bool = False) -> None:
        super().__init__()
        if not isinstance(policy, ActorCriticPolicy) or isinstance(policy, LazyActorCriticPolicy):
            raise TypeError(f"policy must be a plain SB3 ActorCriticPolicy, got {type(policy).__name__}")
        if policy.squash_output:
            # (gSDE's deterministic action is the action head's mean, as without it)
            raise ValueError("policies with squash_output=True are not supported by the deterministic actor")
        space = policy.action_space
        if not isinstance(space, (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary, spaces.Box)):
            raise ValueError(f"unsupported action space {space}")
        self.preprocess = ObservationPreprocessor(policy.observation_space, policy.normalize_images, transpose_image)
        self.features_extractor = policy.pi_features_extractor
        self.policy_net = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net
        self.kind = type(space).__name__
        self.action_dims: list[int] = [int(n) for n in space.nvec] if isinstance(space, spaces.MultiDiscrete) else []
        self.action_shape: list[int] = [int(n) for n in space.shape]
        if isinstance(space, spaces.Box):
            self.register_buffer("action_low", th.as_tensor(space.low, dtype=th.float32), persistent=False)
            self.register_buffer("action_high", th.as_tensor(space.high, dtype=th.float32), persistent=False)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """
        :param obs: Batch of observations
        :return: Batch of actions
        """
        params = self.action_net(self.policy_net(self.features_extractor(self.preprocess(obs))))
        if self.kind == "Discrete":
            return _categorical_mode(params)
        if self.kind == "MultiDiscrete":
            return th.stack([_categorical_mode(logits) for logits in th.split(params, self.action_dims, dim=1)], dim=1)
        if self.kind == "MultiBinary":
            return th.round(th.sigmoid(params))
        actions = params.reshape([-1, *self.action_shape])
        return th.maximum(th.minimum(actions, self.action_high), self.action_low)


def deterministic_actor(policy: ActorCriticPolicy, transpose_image: bool = False) -> nn.Module:
    """
    :class:`DeterministicLazyActor` for a LazyAct policy, :class:`DeterministicActor` for a plain one; both share
    the policy's modules.

    :param policy: The policy
    :param transpose_image: See :class:`ObservationPreprocessor`
    :return: The actor module
    """
    if isinstance(policy, LazyActorCriticPolicy):
        return DeterministicLazyActor(policy, transpose_image=transpose_image)
    return DeterministicActor(policy, transpose_image=transpose_image)


def _lazy_policy(model: BaseAlgorithm | ActorCriticPolicy) -> LazyActorCriticPolicy:
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, LazyActorCriticPolicy):
        raise TypeError(
            f"model must be a LazyPPO model or a LazyActorCriticPolicy, got {type(model).__name__} "
            f"(policy {type(policy).__name__})"
        )
    return policy


def example_observations(policy: ActorCriticPolicy, batch_size: int = 2, transpose_image: bool = False) -> th.Tensor:
    """
    A batch of observations sampled from the policy's observation space, as the exported actor takes them.

    :param policy: The policy
    :param batch_size: Number of observations
    :param transpose_image: Give images channel-last
    :return: The batch, with the observation space's dtype
    """
    space = policy.observation_space
    batch = np.stack([np.asarray(space.sample()) for _ in range(batch_size)])
    if transpose_image:
        batch = batch.transpose(0, 2, 3, 1)
    return th.as_tensor(np.ascontiguousarray(batch))


def build_lazy_actor(model: BaseAlgorithm | ActorCriticPolicy, transpose_image: bool = False) -> DeterministicLazyActor:
    """
    A :class:`DeterministicLazyActor` on a CPU copy of the model's policy, in evaluation mode, without gradients.

    :param model: A LazyPPO model or its policy
    :param transpose_image: See :class:`ObservationPreprocessor`
    :return: The actor module
    """
    policy = clone_policy(_lazy_policy(model))
    actor = DeterministicLazyActor(policy, transpose_image=transpose_image).eval()
    actor.requires_grad_(False)
    return actor


def export_lazy_actor(
    model: BaseAlgorithm | ActorCriticPolicy,
    path: str | Path,
    format: str = "onnx",
    transpose_image: bool = False,
) -> Path:
    """
    Export the deterministic lazy actor (preprocessing, features extractor, actor MLP, skip head, action head;
    see :class:`DeterministicLazyActor`) for deployment without SB3.

    - ``"onnx"``: ``torch.onnx.export`` (dynamo exporter, needs ``onnxscript``); one input ``obs`` with a dynamic
      batch dimension and the observation space's dtype (``bool`` / ``uint8`` / ``float32`` / ``int64``), two
      outputs ``skip`` (int64) and ``action``. Run it with ``onnxruntime.InferenceSession(path).run(None,
      {"obs": batch})``.
    - ``"torchscript"``: ``torch.jit.trace``; load with ``torch.jit.load(path)`` and call it on a tensor batch
      (torch 2.13 marks TorchScript deprecated in favour of ``torch.export``; it still works).

    :param model: A LazyPPO model or its policy
    :param path: File to write
    :param format: ``"onnx"`` or ``"torchscript"``
    :param transpose_image: The exported actor takes channel-last images ``(batch, H, W, C)`` (the raw env's
        layout when SB3 transposed images for training) instead of the policy's channel-first layout
    :return: The path written
    """
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format must be one of {EXPORT_FORMATS}, got {format!r}")
    actor = build_lazy_actor(model, transpose_image=transpose_image)
    example = example_observations(_lazy_policy(model), batch_size=2, transpose_image=transpose_image)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with th.no_grad():
        if format == "onnx":
            th.onnx.export(
                actor,
                (example,),
                str(path),
                input_names=["obs"],
                output_names=["skip", "action"],
                dynamic_shapes=({0: th.export.Dim("batch")},),
                dynamo=True,
                verbose=False,
            )
        else:
            traced = th.jit.trace(actor, (example,))
            th.jit.save(traced, str(path))
    return path


__all__ = [
    "DeterministicActor",
    "DeterministicLazyActor",
    "ObservationPreprocessor",
    "build_lazy_actor",
    "clone_policy",
    "deterministic_actor",
    "example_observations",
    "export_lazy_actor",
    "quantize_acting_policy",
]
