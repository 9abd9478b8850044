"""Deployment of a lazy policy: an action-queue runner and inference / FLOPs / time accounting."""

import copy
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.maskable.policies import MaskableActorCriticPolicy
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecMonitor,
    VecNormalize,
    VecTransposeImage,
    is_vecenv_wrapped,
)
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from sb3_lazyact.common.deploy import deterministic_actor, quantize_acting_policy
from sb3_lazyact.common.distributions import split_composite_space
from sb3_lazyact.common.masks import check_action_masks, get_action_masks, is_action_allowed, is_masking_supported
from sb3_lazyact.common.policies import LazyActorCriticPolicy
from sb3_lazyact.common.validation import check_int_at_least
from sb3_lazyact.common.wrappers import LazyActWrapper, composite_action_space, decode_inner_action

LAZY_ACTING_ATTRIBUTES = ("max_skip", "inner_action_space", "observation_space", "action_space", "obs_to_tensor", "_predict")


def is_lazy_acting(policy: Any) -> bool:
    """
    Whether the runner treats ``policy`` as a lazy policy: a LazyAct policy, or any other policy exposing the
    lazy-acting interface (e.g. TempoDQN's): ``max_skip``, ``inner_action_space``, ``observation_space``,
    ``action_space`` (``composite_action_space(inner_action_space, max_skip)``), ``obs_to_tensor`` and
    ``_predict(obs_tensor, deterministic)`` returning flat actions ``[k, *a]``.

    :param policy: The policy
    :return: True for a lazy policy
    """
    if isinstance(policy, LazyActorCriticPolicy):
        return True
    return not isinstance(policy, ActorCriticPolicy) and all(hasattr(policy, name) for name in LAZY_ACTING_ATTRIBUTES)


def _policy_of(model: BaseAlgorithm | ActorCriticPolicy) -> ActorCriticPolicy:
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if not isinstance(policy, (ActorCriticPolicy, MaskableActorCriticPolicy)) and not is_lazy_acting(policy):
        raise TypeError(
            f"model must be a LazyPPO or PPO model (or a MaskablePPO, or an actor-critic policy), or a policy with the "
            f"lazy-acting interface ({', '.join(LAZY_ACTING_ATTRIBUTES)}) such as TempoDQN's, got {type(model).__name__}"
        )
    return policy  # type: ignore[return-value]


def takes_action_masks(policy: Any) -> bool:
    """
    Whether the runner hands action masks to ``policy``'s forward pass: a LazyAct policy, or sb3-contrib's
    ``MaskableActorCriticPolicy`` (MaskablePPO's).

    :param policy: The policy
    :return: True if its ``_predict`` takes ``action_masks``
    """
    return isinstance(policy, (LazyActorCriticPolicy, MaskableActorCriticPolicy))


class LazyRunner:
    """
    Runs a trained policy on raw (not LazyAct-wrapped) environments, calling the network only when needed.

    One action queue per env: at each primitive step, the envs whose queue is empty are batched into one
    forward pass; a LazyAct policy's decision ``(k, a)`` fills the queue with ``k + 1`` copies of ``a``, and
    every env then takes the first action of its queue. An episode start clears that env's queue. A plain
    SB3 policy (PPO) is run the same way with k = 0, so it infers at every step.

    Deterministic decisions go through :class:`sb3_lazyact.common.deploy.DeterministicLazyActor` (or
    ``DeterministicActor`` for a plain policy), a plain module that shares the acting policy's layers and gives
    the same actions as ``predict`` without building SB3 distribution objects; stochastic ones (and Dict
    observations, or ``use_actor_module=False``) through the policy's ``_predict``. ``inference_seconds`` times
    that forward call only, not the conversion of the observations to a tensor nor of the actions back to numpy.

    The observations the network runs on are checked first: a NaN or infinite entry raises a ValueError (SB3's
    ``predict`` fails on them too, while the actor module would pick an arbitrary action).

    Action masks (``act(obs, action_masks=...)``, sb3-contrib's layout, one row per env): before an env takes its
    next queued action the runner checks it against that env's current mask; an action the mask now rules out
    clears the queue, so the network decides again at that state (a *forced decision*, counted in ``inferences``
    and in ``forced_decisions``) and the invalid action is never returned. The deciding envs' masks go into the
    forward pass of policies that take them (LazyAct policies and MaskablePPO's, see :func:`takes_action_masks`;
    the skip length is not masked); a policy that does not (PPO, TempoDQN) decides unmasked.

    Counters: ``steps``, ``inferences``, ``forward_calls`` and ``inference_seconds`` sum over all envs since the
    runner was built; ``env_steps``, ``env_inferences`` and ``env_inference_seconds`` hold the same per env (the
    time of a batched forward pass split evenly over its rows), so that a caller can count whole episodes only.

    Usage::

        runner = LazyRunner(model, n_envs=env.num_envs)
        obs = env.reset()
        while ...:
            obs, rewards, dones, infos = env.step(runner.act(obs))
            runner.reset(dones)

    :param model: A LazyPPO or PPO model, or its policy
    :param n_envs: Number of environments the runner acts in
    :param deterministic: Use the mode of the policy instead of sampling
    :param acting_policy: Optional replacement of the policy used for the forward pass (e.g. a quantised
        copy from :func:`sb3_lazyact.quantize_acting_policy`); it must take the same inputs and give the same
        outputs
    :param use_actor_module: Run deterministic decisions through the plain actor module (see above); False
        uses the policy's ``_predict`` (SB3's path, with its per-call overhead)
    """

    def __init__(
        self,
        model: BaseAlgorithm | ActorCriticPolicy,
        n_envs: int = 1,
        deterministic: bool = True,
        acting_policy: ActorCriticPolicy | None = None,
        use_actor_module: bool = True,
    ) -> None:
        check_int_at_least("n_envs", n_envs, 1)
        self.policy = _policy_of(model)
        self.acting_policy = acting_policy if acting_policy is not None else self.policy
        self.is_lazy = is_lazy_acting(self.policy)
        if acting_policy is not None:
            _check_acting_policy(self.policy, acting_policy)
        self.n_envs = n_envs
        self.deterministic = deterministic
        self._actor: nn.Module | None = None
        if deterministic and use_actor_module and not isinstance(self.acting_policy.observation_space, spaces.Dict):
            try:
                self._actor = deterministic_actor(self.acting_policy)
            except (TypeError, ValueError):  # spaces or options the plain module does not cover: SB3's path
                self._actor = None
        if self.is_lazy:
            self.max_skip, _ = split_composite_space(self.policy.action_space)
            self.inner_action_space = self.policy.inner_action_space
            self.raw_action_space = None
        else:
            self.max_skip = 0
            self.raw_action_space = self.policy.action_space
        self._queues: list[list[Any]] = [[] for _ in range(n_envs)]
        self.inferences = 0
        self.forward_calls = 0
        self.steps = 0
        self.inference_seconds = 0.0
        self.env_steps = np.zeros(n_envs, dtype=np.int64)
        self.env_inferences = np.zeros(n_envs, dtype=np.int64)
        self.env_inference_seconds = np.zeros(n_envs, dtype=np.float64)
        self.forced_decisions = 0
        self.env_forced_decisions = np.zeros(n_envs, dtype=np.int64)

    def reset(self, episode_starts: np.ndarray | list[bool] | None = None) -> None:
        """
        Clear the queues of the envs whose episode (re)starts.

        :param episode_starts: One bool per env (e.g. the ``dones`` of ``VecEnv.step``); None clears all
        """
        if episode_starts is None:
            self._queues = [[] for _ in range(self.n_envs)]
            return
        for index, start in enumerate(np.asarray(episode_starts).reshape(-1)):
            if start:
                self._queues[index] = []

    def queue_lengths(self) -> list[int]:
        """:return: The number of queued actions of each env"""
        return [len(queue) for queue in self._queues]

    @property
    def acting_path(self) -> str:
        """``"actor_module"`` or ``"predict"``: how decisions are computed (see the class docstring)."""
        return "predict" if self._actor is None else "actor_module"

    def _forward(self, obs_tensor: Any, masks: th.Tensor | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        # The timed region: the network forward (with its preprocessing and the mode / sampling), nothing else
        mask_arguments: dict[str, Any] = {} if masks is None else {"action_masks": masks}
        start = time.perf_counter()
        with th.no_grad():
            if self._actor is None:
                output: Any = self.acting_policy._predict(obs_tensor, deterministic=self.deterministic, **mask_arguments)
            else:
                output = self._actor(obs_tensor, **mask_arguments)
        self.inference_seconds += time.perf_counter() - start
        if isinstance(output, tuple):
            return output[0].cpu().numpy(), output[1].cpu().numpy()
        return output.cpu().numpy()

    def _decide(self, observations: Any, masks: np.ndarray | None = None) -> list[tuple[int, Any]]:
        with th.no_grad():
            obs_tensor, _ = self.acting_policy.obs_to_tensor(observations)
        mask_tensor = None
        if masks is not None and takes_action_masks(self.policy):
            mask_tensor = th.as_tensor(masks, device=self.policy.device)
        output = self._forward(obs_tensor, mask_tensor)
        if isinstance(output, tuple):  # DeterministicLazyActor: (k, a)
            skips, inner_actions = output
            actions = np.concatenate(
                [skips.reshape(-1, 1).astype(inner_actions.dtype), inner_actions.reshape(len(skips), -1)], 1
            )
        else:
            actions = output
        self.forward_calls += 1
        self.inferences += len(actions)
        decisions = []
        for flat in actions:
            if self.is_lazy:
                skip = int(np.rint(flat[0]))
                inner = flat[1:]
                if isinstance(self.inner_action_space, spaces.Box):
                    inner = np.clip(inner, self.inner_action_space.low, self.inner_action_space.high)
                decisions.append((skip, inner))
            else:
                raw = flat
                if isinstance(self.raw_action_space, spaces.Box):
                    raw = np.clip(flat, self.raw_action_space.low, self.raw_action_space.high)
                decisions.append((0, raw))
        return decisions

    def act(self, observations: Any, action_masks: Any = None) -> np.ndarray:
        """
        One primitive action per env; the network runs only for envs whose queue is empty (or whose queued action
        the env's mask now rules out).

        :param observations: Batched observations of the ``n_envs`` envs (as a VecEnv returns them)
        :param action_masks: The envs' current action masks, ``(n_envs, mask size)`` in sb3-contrib's layout (e.g.
            ``sb3_contrib.common.maskable.utils.get_action_masks(vec_env)``), or None
        :return: Batched raw actions, ready for ``VecEnv.step``
        """
        masks = None
        if action_masks is not None:
            masks = check_action_masks(action_masks, self._masked_space, self.n_envs)
            for index, queue in enumerate(self._queues):
                if queue and not is_action_allowed(masks[index], queue[0], self._masked_space):
                    self._queues[index] = []
                    self.forced_decisions += 1
                    self.env_forced_decisions[index] += 1
        empty = [index for index, queue in enumerate(self._queues) if not queue]
        if empty:
            if isinstance(observations, dict):
                subset: Any = {key: np.asarray(value)[empty] for key, value in observations.items()}
            else:
                subset = np.asarray(observations)[empty]
            _check_finite_observations(subset, empty)
            seconds_before = self.inference_seconds
            decisions = self._decide(subset, None if masks is None else masks[empty])
            for index, (skip, inner) in zip(empty, decisions, strict=False):
                self._queues[index] = [inner] * (skip + 1)
            self.env_inferences[empty] += 1
            self.env_inference_seconds[empty] += (self.inference_seconds - seconds_before) / len(empty)
        self.steps += self.n_envs
        self.env_steps += 1
        chosen = [queue.pop(0) for queue in self._queues]
        return np.stack([np.asarray(action) for action in chosen])

    @property
    def _masked_space(self) -> spaces.Space:
        # The space of the queued actions, which the masks are checked against (flat, 0-based for a lazy policy)
        return self.inner_action_space if self.is_lazy else self.raw_action_space

    def to_env_action(self, flat_inner: np.ndarray, env_action_space: spaces.Space) -> Any:
        """
        Decode the flat inner action of one env into the raw env's action format.

        :param flat_inner: Inner action as queued
        :param env_action_space: The raw env's action space
        :return: The action in the raw env's format
        """
        return decode_inner_action(flat_inner, env_action_space)

    @property
    def skip_ratio(self) -> float:
        """Fraction of primitive steps at which no network ran."""
        return 0.0 if self.steps == 0 else 1.0 - self.inferences / self.steps


def _check_finite_observations(observations: Any, env_indices: list[int]) -> None:
    # a cheap np.isfinite over the batch the network is about to run on (integer observations are always finite)
    parts = observations.items() if isinstance(observations, dict) else [(None, observations)]
    for key, values in parts:
        values = np.asarray(values)
        if not np.issubdtype(values.dtype, np.inexact):
            continue
        finite = np.isfinite(values.reshape(len(env_indices), -1)).all(axis=1)
        if not finite.all():
            bad = [env_indices[row] for row in np.flatnonzero(~finite)]
            where = "observation" if key is None else f"observation[{key!r}]"
            raise ValueError(
                f"the {where} of env {bad[0]} (of envs {bad}) contains NaN or inf, so the policy cannot act on it: "
                f"{values[np.flatnonzero(~finite)[0]]!r}. Find the step that produced it by wrapping the VecEnv in "
                "SB3's VecCheckNan(env, raise_exception=True), or fix the env's observations"
            )


def _check_acting_policy(policy: ActorCriticPolicy, acting_policy: ActorCriticPolicy) -> None:
    if not isinstance(acting_policy, ActorCriticPolicy):
        raise TypeError(
            f"acting_policy must be an actor-critic policy (e.g. a quantised copy), got {type(acting_policy).__name__}"
        )
    if isinstance(acting_policy, LazyActorCriticPolicy) != isinstance(policy, LazyActorCriticPolicy):
        raise ValueError(
            f"acting_policy must be of the same kind as the model's policy: got {type(acting_policy).__name__} "
            f"for a model with {type(policy).__name__}"
        )
    for name in ("observation_space", "action_space"):
        if getattr(acting_policy, name) != getattr(policy, name):
            raise ValueError(
                f"acting_policy {name} mismatch: {getattr(acting_policy, name)} but the model has {getattr(policy, name)}"
            )


def count_inference_flops(model: BaseAlgorithm | ActorCriticPolicy, observation_space: spaces.Space | None = None) -> int:
    """
    FLOPs of one deterministic acting forward pass (batch of one), counted by ``torch.utils.flop_counter``.

    :param model: A LazyPPO or PPO model, or its policy
    :param observation_space: Space to sample the observation from (default: the policy's)
    :return: FLOPs per inference
    """
    policy = _policy_of(model)
    space = observation_space or policy.observation_space
    observation = space.sample()
    with th.no_grad():
        obs_tensor, _ = policy.obs_to_tensor(observation)
        counter = FlopCounterMode(display=False)
        with counter:
            policy._predict(obs_tensor, deterministic=True)
    return int(counter.get_total_flops())


def _as_raw_vec_env(env: gym.Env | VecEnv | str) -> VecEnv:
    if isinstance(env, str):
        env = gym.make(env)
    if not isinstance(env, VecEnv):
        if not isinstance(env, gym.Env):
            raise TypeError(f"env must be an env id, a gymnasium.Env or a VecEnv, got {type(env).__name__}")
        if not isinstance(env, Monitor) and not _is_wrapped(env, Monitor):
            env = Monitor(env)
        single_env = env
        env = DummyVecEnv([lambda: single_env])
    if any(env.env_is_wrapped(LazyActWrapper)):
        raise ValueError(
            "env is LazyAct-wrapped: evaluate_lazy_policy runs the policy on the raw env (the runner repeats "
            "actions itself). Build it with make_lazy_vec_env(..., lazy_wrapper=False) or pass the plain env"
        )
    return env


def normalize_like_model(model: Any, env: VecEnv) -> VecEnv:
    """
    Give a raw env the observation normalisation the model was trained with: a model whose training env is a
    ``VecNormalize`` that normalises observations (rl-zoo's ``normalize: true``, kept by ``LazyPPO.from_ppo``) acts on
    normalised observations, so a raw evaluation env is wrapped in a frozen ``VecNormalize`` (``training=False``,
    rewards left raw) with a copy of the model's current observation statistics. An env that already has a
    ``VecNormalize`` is left as it is.

    :param model: The model (an algorithm with ``get_vec_normalize_env``; a bare policy is left alone)
    :param env: The raw VecEnv
    :return: ``env``, wrapped where the model normalises observations
    """
    get_normalizer = getattr(model, "get_vec_normalize_env", None)
    normalizer = get_normalizer() if callable(get_normalizer) else None
    if normalizer is None or not normalizer.norm_obs or is_vecenv_wrapped(env, VecNormalize):
        return env
    frozen = VecNormalize(
        env,
        training=False,
        norm_obs=True,
        norm_reward=False,
        clip_obs=normalizer.clip_obs,
        epsilon=normalizer.epsilon,
        norm_obs_keys=normalizer.norm_obs_keys,
    )
    frozen.obs_rms = copy.deepcopy(normalizer.obs_rms)
    return frozen


def _is_wrapped(env: gym.Env, wrapper: type[gym.Wrapper]) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, wrapper):
            return True
        env = env.env
    return False


def transpose_image_env(policy: ActorCriticPolicy, env: VecEnv) -> VecEnv:
    """
    Give a raw env with channel-last images the channel-first layout SB3 trained the policy on (SB3 wraps training
    envs in ``VecTransposeImage`` the same way).

    :param policy: LazyAct or plain actor-critic policy
    :param env: The raw VecEnv
    :return: ``env``, wrapped in ``VecTransposeImage`` where that makes its observation space the policy's
    """
    space = env.observation_space
    if (
        isinstance(space, spaces.Box)
        and space != policy.observation_space
        and is_image_space(space)
        and not is_image_space_channels_first(space)
        and VecTransposeImage.transpose_space(space) == policy.observation_space
    ):
        return VecTransposeImage(env)
    return env


def check_env_matches_model(policy: ActorCriticPolicy, env: VecEnv) -> None:
    """
    Check that a raw env's spaces fit the policy.

    :param policy: LazyAct or plain actor-critic policy
    :param env: The raw VecEnv
    :raises ValueError: naming the mismatched space
    """
    if env.observation_space != policy.observation_space:
        raise ValueError(
            f"observation_space mismatch: the model expects {policy.observation_space}, the env has {env.observation_space}"
        )
    if is_lazy_acting(policy):
        max_skip, _ = split_composite_space(policy.action_space)
        try:
            expected = composite_action_space(env.action_space, max_skip)
        except (TypeError, ValueError) as error:
            raise ValueError(f"action_space mismatch: {error}") from error
        if expected != policy.action_space:
            raise ValueError(
                f"action_space mismatch: the model acts in {policy.action_space} (skip length first), "
                f"the env's action space {env.action_space} gives {expected}"
            )
    elif env.action_space != policy.action_space:
        raise ValueError(f"action_space mismatch: the model acts in {policy.action_space}, the env in {env.action_space}")


def evaluate_lazy_policy(
    model: Any,
    env: gym.Env | VecEnv | str | Callable[[], Any],
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    count_flops: bool = True,
    acting_policy: ActorCriticPolicy | None = None,
    return_episode_rewards: bool = False,
    quantize: bool = False,
    use_actor_module: bool = True,
) -> dict[str, Any]:
    """
    Evaluate a LazyPPO (or a plain PPO, every step an inference) on a raw env with :class:`LazyRunner`,
    in the spirit of SB3's ``evaluate_policy``: episodes are split evenly across the envs of a VecEnv, and
    the ``Monitor`` statistics (raw rewards, primitive lengths) are used where the env has a Monitor.

    Only the episodes that are reported count: ``steps``, ``inferences``, ``flops`` and ``inference_seconds``
    sum over the ``n_eval_episodes`` episodes whose rewards and lengths are returned, not over the extra
    episodes that envs which already met their share run meanwhile, nor over the unfinished ones left when the
    evaluation stops (SB3's ``evaluate_policy`` leaves those out of its statistics the same way). ``forward_calls``
    counts every batched forward pass that ran.

    Where the env has action masks (an ``action_masks()`` method, e.g. sb3-contrib's ``ActionMasker``) they are read
    at every primitive step and given to the runner (see :class:`LazyRunner`): a queued action the mask rules out
    forces a new decision, counted in ``inferences`` and ``forced_decisions``.

    A model with an ``evaluate_lazy(env, n_eval_episodes=, deterministic=, count_flops=)`` method evaluates
    itself with it: :class:`sb3_lazyact.LazyMAPPO` runs per-agent action queues
    (:func:`sb3_lazyact.mappo.evaluate_lazy_mappo`); ``env`` is then a function returning a new PettingZoo
    ParallelEnv, and the same keys are returned, counted per agent-step (``steps`` sums the live agents'
    primitive steps, ``inferences`` the agents' actor rows, ``mean_reward`` the episode reward summed over the
    agents). ``acting_policy``, ``quantize`` and ``use_actor_module`` do not apply to it (a ValueError if set).

    :param model: A LazyPPO, PPO or MaskablePPO model, or its policy, or a LazyMAPPO model
    :param env: Raw env id, gymnasium env or VecEnv (without LazyActWrapper); for LazyMAPPO a ParallelEnv factory
    :param n_eval_episodes: Episodes to run (>= 1)
    :param deterministic: Use the mode of the policy
    :param count_flops: Count the FLOPs of one inference with ``torch.utils.flop_counter``
    :param acting_policy: Optional replacement policy for the forward pass (e.g. quantised)
    :param return_episode_rewards: Also return the per-episode rewards and lengths
    :param quantize: Act with an int8 copy of the policy (:func:`sb3_lazyact.quantize_acting_policy`); cannot be
        combined with ``acting_policy``. FLOPs are still counted on the float model (``torch.utils.flop_counter``
        does not count quantised kernels)
    :param use_actor_module: See :class:`LazyRunner`
    :return: ``mean_reward``, ``std_reward`` (undiscounted primitive returns), ``mean_length``,
        ``skip_ratio``, ``inferences``, ``forward_calls``, ``forced_decisions`` (decisions forced by a mask that
        ruled out the queued action), ``action_masks`` (whether the env gave masks), ``steps`` (primitive),
        ``flops_per_inference``, ``flops`` (both of the float model), ``inference_seconds``, ``torch_threads``, ``quantized``,
        ``acting_path`` (and ``episode_rewards``, ``episode_lengths``)
    :raises ValueError: for an observation with NaN or inf entries where the network would run on it (see
        :class:`LazyRunner`), among the argument checks
    """
    check_int_at_least("n_eval_episodes", n_eval_episodes, 1)
    # A model that runs its own queues (LazyMAPPO: per agent) says so with an ``evaluate_lazy`` method; this layer
    # knows no algorithm
    evaluate_lazy = getattr(model, "evaluate_lazy", None)
    if callable(evaluate_lazy):
        if quantize or acting_policy is not None or not use_actor_module:
            raise ValueError(
                f"quantize, acting_policy and use_actor_module=False are not supported for {type(model).__name__} models"
            )
        result = evaluate_lazy(env, n_eval_episodes=n_eval_episodes, deterministic=deterministic, count_flops=count_flops)
        if not return_episode_rewards:
            del result["episode_rewards"], result["episode_lengths"]
        return result
    policy = _policy_of(model)
    if quantize:
        if acting_policy is not None:
            raise ValueError("quantize=True builds its own acting_policy: pass one or the other, got both")
        acting_policy = quantize_acting_policy(policy)
    vec_env = normalize_like_model(model, transpose_image_env(policy, _as_raw_vec_env(env)))  # type: ignore[arg-type]
    check_env_matches_model(policy, vec_env)
    is_monitored = is_vecenv_wrapped(vec_env, VecMonitor) or vec_env.env_is_wrapped(Monitor)[0]

    n_envs = vec_env.num_envs
    runner = LazyRunner(
        policy, n_envs=n_envs, deterministic=deterministic, acting_policy=acting_policy, use_actor_module=use_actor_module
    )
    episode_rewards: list[float] = []
    episode_lengths: list[int] = []
    # the runner's per-env counters when each env's current episode began; an episode adds its share to the totals
    # only when it is reported
    episode_start_steps = np.zeros(n_envs, dtype=np.int64)
    episode_start_inferences = np.zeros(n_envs, dtype=np.int64)
    episode_start_seconds = np.zeros(n_envs, dtype=np.float64)
    episode_start_forced = np.zeros(n_envs, dtype=np.int64)
    counted_steps = counted_inferences = counted_forced = 0
    counted_seconds = 0.0
    use_masks = is_masking_supported(vec_env)
    episode_counts = np.zeros(n_envs, dtype=int)
    episode_count_targets = np.array([(n_eval_episodes + i) // n_envs for i in range(n_envs)], dtype=int)
    current_rewards = np.zeros(n_envs)
    current_lengths = np.zeros(n_envs, dtype=int)
    env_action_space = vec_env.action_space
    observations = vec_env.reset()
    while (episode_counts < episode_count_targets).any():
        queued = runner.act(observations, action_masks=get_action_masks(vec_env) if use_masks else None)
        actions = [runner.to_env_action(action, env_action_space) for action in queued]
        observations, rewards, dones, infos = vec_env.step(np.stack([np.asarray(a) for a in actions]))
        current_rewards += rewards
        current_lengths += 1
        for index in range(n_envs):
            if not dones[index]:
                continue
            info = infos[index]
            if is_monitored and "episode" not in info:
                continue  # e.g. a life lost inside a game the Monitor reports as one episode: that episode goes on
            if episode_counts[index] < episode_count_targets[index]:
                if is_monitored:
                    episode_rewards.append(float(info["episode"]["r"]))
                    episode_lengths.append(int(info["episode"]["l"]))
                else:
                    episode_rewards.append(float(current_rewards[index]))
                    episode_lengths.append(int(current_lengths[index]))
                episode_counts[index] += 1
                counted_steps += int(runner.env_steps[index] - episode_start_steps[index])
                counted_inferences += int(runner.env_inferences[index] - episode_start_inferences[index])
                counted_seconds += float(runner.env_inference_seconds[index] - episode_start_seconds[index])
                counted_forced += int(runner.env_forced_decisions[index] - episode_start_forced[index])
            episode_start_steps[index] = runner.env_steps[index]
            episode_start_forced[index] = runner.env_forced_decisions[index]
            episode_start_inferences[index] = runner.env_inferences[index]
            episode_start_seconds[index] = runner.env_inference_seconds[index]
        current_rewards[dones] = 0
        current_lengths[dones] = 0
        runner.reset(dones)

    flops_per_inference = count_inference_flops(policy) if count_flops else None
    result: dict[str, Any] = {
        "mean_reward": float(np.mean(episode_rewards)),
        "std_reward": float(np.std(episode_rewards)),
        "mean_length": float(np.mean(episode_lengths)),
        "episodes": len(episode_rewards),
        "skip_ratio": 1.0 - counted_inferences / counted_steps,
        "inferences": counted_inferences,
        "forward_calls": runner.forward_calls,
        "forced_decisions": counted_forced,
        "action_masks": use_masks,
        "steps": counted_steps,
        "flops_per_inference": flops_per_inference,
        "flops": None if flops_per_inference is None else flops_per_inference * counted_inferences,
        "inference_seconds": counted_seconds,
        "torch_threads": th.get_num_threads(),
        "quantized": bool(quantize),
        "acting_path": runner.acting_path,
    }
    if return_episode_rewards:
        result["episode_rewards"] = episode_rewards
        result["episode_lengths"] = episode_lengths
    return result


def per_step_ratio(result: dict[str, Any], baseline: dict[str, Any], key: str) -> float:
    """
    ``result[key]`` per primitive step over ``baseline[key]`` per primitive step, for two
    :func:`evaluate_lazy_policy` results. Totals over episodes of different lengths do not compare (a policy
    whose episodes end sooner would look cheaper); costs per primitive step do. For FLOPs this is
    ``(flops_per_inference * (1 - skip_ratio))`` of ``result`` over the same of ``baseline``.

    :param result: The evaluation of the model to compare (e.g. the LazyPPO)
    :param baseline: The evaluation of the model to compare with (e.g. the PPO), on the same task
    :param key: A total over the evaluation: ``"flops"``, ``"inference_seconds"`` or ``"inferences"``
    :return: The ratio; NaN where a value is missing (FLOPs not counted) or the baseline's is zero
    """
    values = (result.get(key), result.get("steps"), baseline.get(key), baseline.get("steps"))
    if any(value is None for value in values) or not values[1] or not values[2] or not values[3]:
        return float("nan")
    value, steps, baseline_value, baseline_steps = (float(v) for v in values)  # type: ignore[arg-type]
    return (value / steps) / (baseline_value / baseline_steps)


EVALUATION_COLUMNS = (
    "model",
    "return (mean +- std)",
    "mean length",
    "skip ratio",
    "inferences",
    "steps",
    "FLOPs / inference",
    "total FLOPs",
    "inference s",
)


def format_evaluation_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    """
    A markdown table of :func:`evaluate_lazy_policy` results, one row per model.

    :param rows: ``(name, result)`` pairs
    :return: The table
    """
    lines = ["| " + " | ".join(EVALUATION_COLUMNS) + " |", "|" + "---|" * len(EVALUATION_COLUMNS)]
    for name, result in rows:
        per_inference = result["flops_per_inference"]
        cells = [
            name,
            f"{result['mean_reward']:.2f} +- {result['std_reward']:.2f}",
            f"{result['mean_length']:.1f}",
            f"{result['skip_ratio']:.3f}",
            str(result["inferences"]),
            str(result["steps"]),
            "n/a" if per_inference is None else f"{per_inference:,}",
            "n/a" if result["flops"] is None else f"{result['flops']:.4g}",
            f"{result['inference_seconds']:.4f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
