"""LazyIMPALA: IMPALA with LazyAct on Ray core, the LazyAct paper's own single-agent algorithm."""

import contextlib
import functools
import logging
import os
import sys
import time
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, obs_as_tensor, safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_lazyact.common.buffers import semi_mdp_vtrace
from sb3_lazyact.common.env_util import make_lazy_vec_env
from sb3_lazyact.common.lagrangian import LagrangianCallback, check_target_skip_ratio, resolve_lagrangian_callback
from sb3_lazyact.common.losses import LAGRANGIAN_SCALES, LossLog, lazy_policy_gradient_loss, lazy_ppo_loss
from sb3_lazyact.common.policies import (
    LazyActorCriticCnnPolicy,
    LazyActorCriticPolicy,
    LazyMultiInputActorCriticPolicy,
    default_skip_initialisation,
)
from sb3_lazyact.common.semi_mdp import bootstrap_truncation, decision_cost, decisions_per_rollout
from sb3_lazyact.common.training import (
    LazyAlgorithmMixin,
    PrimitiveStepProgressBar,
    callbacks_as_list,
    walk_callbacks,
)
from sb3_lazyact.common.validation import (
    check_choice,
    check_int_at_least,
    check_lazy_settings,
    check_non_negative_float,
    check_positive_float,
    check_skip_ent_coef,
)
from sb3_lazyact.common.wrappers import check_gamma, check_max_skip, composite_action_space
from sb3_lazyact.impala.actors import (
    TRAJECTORY_FIELDS,
    LazyRolloutWorker,
    concatenate_observations,
    flatten_leading,
    make_remote_worker,
)

SelfLazyIMPALA = TypeVar("SelfLazyIMPALA", bound="LazyIMPALA")


class VTraceSamples(NamedTuple):
    """
    One learner batch as :func:`sb3_lazyact.common.losses.lazy_ppo_loss` reads it: the V-trace advantages and targets
    of both critics, the critics' estimates before the first gradient step and the behaviour policy's
    ``log mu_k(k | s)`` (flattened over decisions and trajectories).
    """

    old_values: th.Tensor
    old_cost_values: th.Tensor
    old_skip_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    cost_advantages: th.Tensor
    cost_returns: th.Tensor


# SB3 PPO's rollout (primitive steps): the default multiplier adjusts alpha once per this many primitive steps'
# worth of decisions consumed, the cadence at which LazyPPO's per-rollout PI controller acts with SB3's defaults
SB3_PPO_N_STEPS = 2048

# The LazyAct authors' learning rate: 3e-4 annealed linearly to 0 over the run
DEFAULT_LEARNING_RATE = LinearSchedule(3e-4, 0.0, 1.0)

DISTRIBUTED_HINT = "pip install 'sb3-lazyact[distributed]' (Ray core)"


def _import_ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError as error:
        raise ImportError(
            f"LazyIMPALA runs its actors on Ray, which is not installed ({error}): {DISTRIBUTED_HINT}"
        ) from error
    return ray


def make_actor_env(
    env_id: str | Callable[..., gym.Env],
    n_envs: int,
    max_skip: int,
    gamma: float,
    env_kwargs: dict[str, Any] | None,
    vec_env_kwargs: dict[str, Any] | None,
    seed: int | None,
) -> VecEnv:
    """
    The VecEnv of one actor (and of the learner's local env): :func:`sb3_lazyact.make_lazy_vec_env`.

    :param env_id: Env id or a callable returning an env
    :param n_envs: Envs of the actor
    :param max_skip: K
    :param gamma: Discount inside a decision
    :param env_kwargs: Keyword arguments of the env constructor
    :param vec_env_kwargs: Further keyword arguments of :func:`sb3_lazyact.make_lazy_vec_env` (``wrapper_class``,
        ``frame_stack``, ``atari``, ...)
    :param seed: Seed of the first env
    :return: The VecEnv
    """
    return make_lazy_vec_env(
        env_id, n_envs=n_envs, max_skip=max_skip, gamma=gamma, seed=seed, env_kwargs=env_kwargs, **(vec_env_kwargs or {})
    )


class LazyIMPALA(LazyAlgorithmMixin, BaseAlgorithm):
    """
    IMPALA (Espeholt et al., ICML 2018) with LazyAct, on Ray core: ``n_actors`` Ray actors each step
    ``envs_per_actor`` lazy envs with a copy of the learner's policy (int8 by default) and send back trajectories of
    ``unroll_length`` decisions; the learner corrects for their lag with V-trace, for the reward critic and the
    cost critic alike (bootstrap discount ``gamma^n`` per decision, :func:`sb3_lazyact.common.buffers.semi_mdp_vtrace`),
    and takes one gradient step per batch of ``batch_size`` trajectories. An actor that skips spends its time
    stepping envs instead of running its network, so it generates more experience per second.

    The policy, the composite action space, the zip format and the multiplier are LazyPPO's: a LazyIMPALA model is
    evaluated, exported and deployed as a LazyPPO one (:func:`sb3_lazyact.evaluate_lazy_policy`,
    :func:`sb3_lazyact.export_lazy_actor`, ``sb3-lazyact eval``), and :meth:`from_ppo` starts it from a pre-trained
    PPO. ``max_skip=0`` is plain IMPALA with the same code.

    The multiplier is a :class:`sb3_lazyact.LagrangianCallback` counted in learner steps, measuring the skip ratio
    of the decisions the learner consumed (of their deployed skip lengths by default, as LazyPPO). Its default
    cadence is derived from the batch size: one adjustment per ``round(2048 * (1 - eps) / (batch_size *
    unroll_length))`` learner steps (at least 1), i.e. per SB3-PPO rollout's worth of decisions, with LazyPPO's
    PI gains per adjustment, so that alpha moves at LazyPPO's speed per primitive step whatever the batch settings.

    Units: ``total_timesteps`` and ``num_timesteps`` count primitive env steps consumed by the learner;
    ``_num_decisions`` decisions (inferences); ``_n_updates`` learner steps; ``_n_gradient_steps`` gradient steps
    (``n_epochs`` per learner step).

    Ray: ``address=None`` starts a local Ray instance with this machine's CPUs (at least ``n_actors``) for the
    duration of each ``learn`` and shuts it down afterwards; ``address="auto"`` or ``"ray://host:10001"`` joins a
    cluster (left running). A Ray instance already started with ``ray.init`` is used as it is. An actor that dies
    is replaced by a new one and training goes on (its unfinished trajectories are lost, none the learner
    consumed); ``actor_restarts`` counts them.

    :param policy: The policy model (MlpPolicy, CnnPolicy, MultiInputPolicy)
    :param env: Env id or a callable returning a gymnasium env (each actor builds its own copies, so an env object
        cannot be passed)
    :param n_actors: Ray actors generating experience
    :param envs_per_actor: Envs each actor steps, batched in one forward pass per decision step
    :param unroll_length: Decisions per env per trajectory
    :param batch_size: Trajectories per learner step (at least; whole actor rollouts are consumed)
    :param max_skip: K, the largest skip length (0: plain IMPALA)
    :param target_skip_ratio: eps, in ``[0, K / (K + 1))``; 0 trains unconstrained
    :param quantize_actors: Actors act with an int8 (``torch.ao.quantization.quantize_dynamic``) copy of the policy
    :param address: Ray address (None: a local instance; ``"auto"``, ``"ray://..."``: a cluster)
    :param weight_sync_interval: Learner steps between two publications of the weights to the actors (each actor
        pulls the newest before its next trajectory)
    :param n_epochs: Gradient steps on each batch (IMPALA's 1). More than one reuses the batch, which is only sound
        with ``clip_range``
    :param clip_range: None: IMPALA's policy gradient on V-trace advantages (the importance weights truncated at
        ``vtrace_rho_bar``). A float: PPO's clipped surrogate of the ratio pi / mu between the learner's policy and
        the actor's behaviour policy, per factor as in LazyPPO, on the same V-trace advantages (APPO, as RLlib
        calls it); with ``n_epochs > 1`` it keeps the reused batch's steps close to the behaviour policy
    :param learning_rate: Adam's learning rate (default 3e-4 annealed linearly to 0, the LazyAct authors' schedule)
    :param gamma: Discount factor
    :param vtrace_rho_bar: Truncation of the importance weights in V-trace's temporal differences and in the
        policy-gradient advantage
    :param vtrace_c_bar: Truncation of V-trace's trace coefficients
    :param ent_coef: Entropy coefficient of the action factor
    :param skip_ent_coef: Entropy coefficient of the skip factor: a float (< 0 penalises the entropy of ``pi_k``)
        or a schedule of the progress remaining, as in :class:`sb3_lazyact.LazyPPO`
    :param vf_coef: Coefficient of the reward critic's loss
    :param cost_vf_coef: Coefficient of the cost critic's loss
    :param max_grad_norm: Clip of the gradient norm, over all parameters at once (IMPALA's 40). One step trains the
        actor and both critics, so a tight clip (PPO's 0.5) lets the value loss set the size of the policy's step:
        measured on CartPole-v1 (2 seeds, learning rate 1e-3, 200k to 250k steps), 0.5 reached 500 on one seed and
        collapsed to 145 on the other, 40 reached 500 on both
    :param normalize_advantage: Standardise the reward advantage of the action factor over each batch (off by
        default, as in IMPALA: measured on CartPole-v1, the standardised advantage learned and then collapsed, as it
        keeps the step size constant once the advantages shrink; the skip factor's Lagrangian advantage is scaled by
        ``lagrangian_scale`` either way)
    :param alpha_lr: Integral gain of the multiplier, per adjustment
    :param alpha_kp: Proportional gain (PID Lagrangian when > 0)
    :param alpha_kd: Derivative gain
    :param alpha_update_interval: Learner steps between two adjustments of alpha (None: derived, see above)
    :param initial_alpha: Starting value of alpha
    :param skip_ratio_tolerance: Hold the skip ratio in ``[eps, eps + tolerance]`` (None: one-sided), as LazyPPO
    :param alpha_measure: ``"deployed"`` or ``"sampled"`` skip ratio (see :class:`sb3_lazyact.LagrangianCallback`)
    :param cost_type: ``"ratio"`` or ``"constant"`` (see :class:`sb3_lazyact.LazyPPO`)
    :param cost_horizon: ``"myopic"`` or ``"discounted"`` (see :class:`sb3_lazyact.LazyPPO`)
    :param lagrangian_callback: Your own multiplier; by default one is built from the arguments above
    :param lagrangian_scale: Units of alpha: ``"reward"``, ``"both"`` or ``"none"`` (see :class:`sb3_lazyact.LazyPPO`)
    :param factored_policy_loss: The skip factor carries the Lagrangian advantage, the action factor the reward's
        (see :func:`sb3_lazyact.common.losses.lazy_policy_gradient_loss`)
    :param trainable: ``"all"`` or ``"heads"`` (see :class:`sb3_lazyact.LazyPPO`)
    :param skip_lr_scale: Learning-rate factor of the skip head
    :param env_kwargs: Keyword arguments of the env constructor
    :param vec_env_kwargs: Further keyword arguments of :func:`sb3_lazyact.make_lazy_vec_env` for every actor's
        envs (``wrapper_class``, ``frame_stack``, ``atari``, ...)
    :param stats_window_size: Episodes averaged in the ``rollout/`` logs
    :param tensorboard_log: TensorBoard log folder
    :param policy_kwargs: Keyword arguments of the policy
    :param verbose: Verbosity level
    :param seed: Seed of the learner (actor i's envs are seeded ``seed + 1000 * (i + 1)``)
    :param device: Device of the learner (actors act on the CPU)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[assignment]
        "MlpPolicy": LazyActorCriticPolicy,
        "CnnPolicy": LazyActorCriticCnnPolicy,
        "MultiInputPolicy": LazyMultiInputActorCriticPolicy,
    }
    policy: LazyActorCriticPolicy  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[LazyActorCriticPolicy],
        env: str | Callable[..., gym.Env] | None,
        n_actors: int = 2,
        envs_per_actor: int = 8,
        unroll_length: int = 5,
        batch_size: int = 32,
        max_skip: int = 9,
        target_skip_ratio: float = 0.0,
        quantize_actors: bool = True,
        address: str | None = None,
        weight_sync_interval: int = 1,
        n_epochs: int = 1,
        clip_range: float | None = None,
        learning_rate: float | Schedule = DEFAULT_LEARNING_RATE,
        gamma: float = 0.99,
        vtrace_rho_bar: float = 1.0,
        vtrace_c_bar: float = 1.0,
        ent_coef: float = 0.01,
        skip_ent_coef: float | Schedule = 0.0,
        vf_coef: float = 0.5,
        cost_vf_coef: float = 0.5,
        max_grad_norm: float = 40.0,
        normalize_advantage: bool = False,
        alpha_lr: float = 2.0,
        alpha_kp: float = 2.0,
        alpha_kd: float = 0.0,
        alpha_update_interval: int | None = None,
        initial_alpha: float = 0.0,
        skip_ratio_tolerance: float | None = 0.05,
        alpha_measure: str = "deployed",
        cost_type: str = "ratio",
        cost_horizon: str = "myopic",
        lagrangian_callback: LagrangianCallback | None = None,
        lagrangian_scale: str = "reward",
        factored_policy_loss: bool = True,
        trainable: str = "all",
        skip_lr_scale: float = 1.0,
        env_kwargs: dict[str, Any] | None = None,
        vec_env_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if _init_setup_model and not (isinstance(env, str) or callable(env)):
            raise TypeError(
                "env must be an env id or a callable returning a gymnasium env (each Ray actor builds its own "
                f"copies), got {type(env).__name__}; for a custom env pass its class or a function that makes it"
            )
        self.max_skip = check_max_skip(max_skip)
        gamma = check_gamma(gamma)
        self.cost_type, self.cost_horizon, self.trainable, self.skip_lr_scale = check_lazy_settings(
            cost_type, cost_horizon, trainable, skip_lr_scale
        )
        if not callable(learning_rate):
            check_non_negative_float("learning_rate", learning_rate, "0 freezes the weights")
        for name, value in (("ent_coef", ent_coef), ("vf_coef", vf_coef), ("cost_vf_coef", cost_vf_coef)):
            check_non_negative_float(name, value)
        check_skip_ent_coef(skip_ent_coef)
        for name, value in (
            ("max_grad_norm", max_grad_norm),
            ("vtrace_rho_bar", vtrace_rho_bar),
            ("vtrace_c_bar", vtrace_c_bar),
        ):
            check_positive_float(name, value)
        if clip_range is not None:
            check_positive_float("clip_range", clip_range)
        for name, value, meaning in (
            ("n_actors", n_actors, "Ray actors"),
            ("envs_per_actor", envs_per_actor, "envs per actor"),
            ("unroll_length", unroll_length, "decisions per trajectory"),
            ("batch_size", batch_size, "trajectories per learner step"),
            ("weight_sync_interval", weight_sync_interval, "learner steps between weight publications"),
            ("n_epochs", n_epochs, "gradient steps per batch"),
        ):
            check_int_at_least(name, value, 1, meaning)
        target_skip_ratio = check_target_skip_ratio(target_skip_ratio, self.max_skip)
        if alpha_update_interval is None:
            alpha_update_interval = max(
                1, round(decisions_per_rollout(SB3_PPO_N_STEPS, target_skip_ratio) / (batch_size * unroll_length))
            )
        lagrangian_callback = resolve_lagrangian_callback(
            lagrangian_callback,
            target_skip_ratio,
            self.max_skip,
            alpha_lr=alpha_lr,
            update_interval=alpha_update_interval,
            initial_alpha=initial_alpha,
            alpha_kp=alpha_kp,
            alpha_kd=alpha_kd,
            per_rollout=False,
            tolerance=skip_ratio_tolerance,
            measure=alpha_measure,
        )
        self.lagrangian_callback = lagrangian_callback
        clip_range = None if clip_range is None else float(clip_range)
        # batch_size, n_epochs, clip_range, normalize_advantage, skip_ent_coef, cost_vf_coef and the counters
        self._init_lazy_settings(locals())
        self.env_id = env
        self.env_kwargs = env_kwargs
        self.vec_env_kwargs = vec_env_kwargs
        self.n_actors = n_actors
        self.envs_per_actor = envs_per_actor
        self.unroll_length = unroll_length
        self.quantize_actors = bool(quantize_actors)
        self.address = address
        self.weight_sync_interval = weight_sync_interval
        self.gamma = gamma
        self.vtrace_rho_bar = float(vtrace_rho_bar)
        self.vtrace_c_bar = float(vtrace_c_bar)
        self.ent_coef = ent_coef
        self.vf_coef = vf_coef
        self.max_grad_norm = max_grad_norm
        self.factored_policy_loss = factored_policy_loss
        self.lagrangian_scale = check_choice("lagrangian_scale", lagrangian_scale, LAGRANGIAN_SCALES)
        self.actor_restarts = 0
        self._actors: list[Any] = []
        self._pending: dict[Any, int] = {}
        self._weights_ref: Any = None
        self._weights_version = -1
        self._ray_started = False
        if isinstance(policy, str) or (isinstance(policy, type) and issubclass(policy, LazyActorCriticPolicy)):
            policy_kwargs = default_skip_initialisation(policy_kwargs, lagrangian_callback.target_skip_ratio)
        local_env = self._make_env(1, seed) if env is not None and _init_setup_model else None
        super().__init__(
            policy,
            local_env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            monitor_wrapper=False,
            seed=seed,
            use_sde=False,
            supported_action_spaces=(spaces.MultiDiscrete, spaces.Box),
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ environment and model
    def _env_factory(self, n_envs: int) -> Callable[[int | None], VecEnv]:
        return functools.partial(
            make_actor_env, self.env_id, n_envs, self.max_skip, self.gamma, self.env_kwargs, self.vec_env_kwargs
        )

    def _make_env(self, n_envs: int, seed: int | None) -> VecEnv:
        return self._env_factory(n_envs)(seed)

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        )
        if not isinstance(self.policy, LazyActorCriticPolicy):
            raise TypeError(f"policy must be a LazyActorCriticPolicy, got {type(self.policy).__name__}")
        self.policy = self.policy.to(self.device)
        self._build_lazy_optimizer()

    def _excluded_save_params(self) -> list[str]:
        # Ray handles and object references live only during learn()
        return [*super()._excluded_save_params(), "_actors", "_pending", "_weights_ref", "_ray_started"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    # ------------------------------------------------------------------ Ray actors
    @property
    def actors(self) -> list[Any]:
        """The Ray actor handles of the running ``learn`` (empty outside it)."""
        return list(self._actors)

    def _start_ray(self) -> None:
        ray = _import_ray()
        if ray.is_initialized():
            return
        options: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=self.verbose >= 2)
        if self.address is None:
            options["num_cpus"] = max(self.n_actors, os.cpu_count() or 1)
        else:
            options["address"] = self.address
        ray.init(**options)
        self._ray_started = self.address is None

    def _new_actor(self, index: int) -> Any:
        seed = None if self.seed is None else self.seed + 1000 * (index + 1) + 7919 * self.actor_restarts
        worker_class = make_remote_worker(num_cpus=1 if self.address is not None else 0)
        return worker_class.remote(*self._worker_arguments(self.envs_per_actor, seed))

    def _worker_arguments(self, n_envs: int, seed: int | None) -> tuple[Any, ...]:
        """The arguments of :class:`LazyRolloutWorker` (in-process or as a Ray actor) for this model."""
        return (
            self._env_factory(n_envs),
            self.policy_class,
            self.observation_space,
            self.action_space,
            self.policy_kwargs,
            self.unroll_length,
            self.quantize_actors,
            seed,
        )

    def _publish_weights(self) -> None:
        ray = _import_ray()
        state_dict = {name: tensor.detach().cpu() for name, tensor in self.policy.state_dict().items()}
        self._weights_ref = ray.put(state_dict)
        self._weights_version = self._n_updates

    def _submit(self, index: int) -> None:
        future = self._actors[index].rollout.remote([self._weights_ref], self._weights_version)
        self._pending[future] = index

    def _start_actors(self) -> None:
        self._start_ray()
        self._publish_weights()
        self._actors = [self._new_actor(index) for index in range(self.n_actors)]
        for index in range(self.n_actors):
            self._submit(index)

    def _replace_actor(self, index: int) -> None:
        ray = _import_ray()
        with contextlib.suppress(Exception):
            ray.kill(self._actors[index], no_restart=True)
        self.actor_restarts += 1
        if self.verbose >= 1:
            print(f"LazyIMPALA: actor {index} died, starting a new one ({self.actor_restarts} restarts so far)")
        self._actors[index] = self._new_actor(index)
        self._submit(index)

    def _stop_actors(self) -> None:
        ray = _import_ray()
        for actor in self._actors:
            with contextlib.suppress(Exception):
                ray.kill(actor, no_restart=True)
        self._actors = []
        self._pending = {}
        self._weights_ref = None
        if self._ray_started:
            ray.shutdown()
            self._ray_started = False

    def _gather_rollouts(self) -> list[dict[str, Any]]:
        """Wait for whole actor rollouts until at least ``batch_size`` trajectories arrived; resubmit each actor."""
        ray = _import_ray()
        rollouts: list[dict[str, Any]] = []
        n_trajectories = 0
        while n_trajectories < self.batch_size:
            ready, _ = ray.wait(list(self._pending), num_returns=1)
            index = self._pending.pop(ready[0])
            try:
                rollout = ray.get(ready[0])
            except (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError):
                self._replace_actor(index)
                continue
            self._submit(index)
            rollouts.append(rollout)
            n_trajectories += rollout["rewards"].shape[1]
        return rollouts

    # ------------------------------------------------------------------ learning
    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        callbacks = callbacks_as_list(callback)
        for item in walk_callbacks(callbacks):
            if isinstance(item, LagrangianCallback):
                raise ValueError(
                    "callback includes a LagrangianCallback: a LazyIMPALA has one multiplier, built from its arguments "
                    "or given as LazyIMPALA(..., lagrangian_callback=...)"
                )
        if progress_bar:
            callbacks.append(PrimitiveStepProgressBar())
        combined = CallbackList(callbacks)
        combined.init_callback(self)
        return combined

    def learn(  # type: ignore[override]
        self: SelfLazyIMPALA,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 10,
        tb_log_name: str = "LazyIMPALA",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLazyIMPALA:
        """
        Train until the learner has consumed ``total_timesteps`` primitive steps (rounded up to a whole batch).
        The Ray actors start at the beginning of each call and are stopped at its end; with
        ``reset_num_timesteps=False`` the counters, alpha, the multiplier's window and the optimiser carry on
        (the actors' episodes restart).

        :param total_timesteps: Primitive env steps
        :param callback: SB3 callback(s), called once per learner step
        :param log_interval: Dump the logger every ``log_interval`` learner steps
        :param tb_log_name: TensorBoard run name
        :param reset_num_timesteps: Restart the step and decision counters
        :param progress_bar: Show SB3's progress bar in primitive steps
        :return: self
        """
        check_int_at_least("total_timesteps", total_timesteps, 1, "primitive steps")
        if self.env_id is None:
            raise ValueError("this LazyIMPALA has no env id: load it with LazyIMPALA.load(path, env=env_id)")
        if reset_num_timesteps:
            self._num_decisions = 0
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        self._start_actors()
        try:
            while self.num_timesteps < total_timesteps:
                rollouts = self._gather_rollouts()
                self.train(rollouts)
                if self._n_updates % self.weight_sync_interval == 0:
                    self._publish_weights()
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval > 0 and self._n_updates % log_interval == 0:
                    self._dump_logs()
        finally:
            self._stop_actors()
        callback.on_training_end()
        return self

    def train(self, rollouts: list[dict[str, Any]]) -> None:  # type: ignore[override]
        """
        One learner step on actor rollouts: V-trace targets and advantages for both critics, the LazyAct
        policy-gradient loss (:func:`sb3_lazyact.common.losses.lazy_policy_gradient_loss`; with ``clip_range``,
        the clipped surrogate of :func:`sb3_lazyact.common.losses.lazy_ppo_loss` against the behaviour policy), one
        Adam step per epoch (``n_epochs``), and the multiplier's measurement and adjustment (``learn`` then
        publishes the new weights to the actors).

        :param rollouts: Outputs of :meth:`sb3_lazyact.impala.actors.LazyRolloutWorker.rollout`
        """
        batch = self._stack_rollouts(rollouts)
        n_steps, n_trajectories = batch["rewards"].shape
        primitive_steps = batch["primitive_steps"]
        self.num_timesteps += int(primitive_steps.sum())
        self._num_decisions += primitive_steps.size
        for rollout in rollouts:
            self.ep_info_buffer.extend(rollout["episodes"])  # type: ignore[union-attr]
        self._update_learning_rate(self.policy.optimizer)
        self.policy.set_training_mode(True)

        discounts = (self.gamma**primitive_steps).astype(np.float32)
        rewards = batch["rewards"].copy()
        costs = decision_cost(
            batch["inference_costs"], primitive_steps.astype(np.float32), self.cost_type, self.target_skip_ratio
        )
        observations = obs_as_tensor(flatten_leading(batch["observations"]), self.device)  # type: ignore[arg-type]
        actions = th.as_tensor(batch["actions"].reshape(n_steps * n_trajectories, -1), device=self.device)

        def evaluate() -> tuple[th.Tensor, ...]:
            values, cost_values, *log_probs_and_entropies = self.policy.evaluate_actions(observations, actions)
            return values.flatten(), cost_values.flatten(), *log_probs_and_entropies

        values, cost_values, skip_log_prob, action_log_prob, skip_entropy, action_entropy = evaluate()
        behaviour_skip_log_prob = batch["behaviour_skip_log_probs"]
        behaviour_action_log_prob = batch["behaviour_action_log_probs"]
        with th.no_grad():
            last_values, last_cost_values = self.policy.predict_values_and_costs(
                obs_as_tensor(batch["last_observations"], self.device)  # type: ignore[arg-type]
            )
            if len(batch["truncation_index"]) > 0:
                end_values, end_cost_values = self.policy.predict_values_and_costs(
                    obs_as_tensor(batch["truncation_observations"], self.device)  # type: ignore[arg-type]
                )
                for row, (step, column) in enumerate(batch["truncation_index"]):
                    rewards[step, column], costs[step, column] = bootstrap_truncation(
                        rewards[step, column],
                        costs[step, column],
                        discounts[step, column],
                        end_values[row].item(),
                        end_cost_values[row].item(),
                        self.cost_horizon,
                    )
            log_rhos = (skip_log_prob + action_log_prob).cpu().numpy().reshape(n_steps, n_trajectories) - (
                behaviour_skip_log_prob + behaviour_action_log_prob
            )
        trace_options = dict(log_rhos=log_rhos, rho_bar=self.vtrace_rho_bar, c_bar=self.vtrace_c_bar)
        cost_discounts = np.zeros_like(discounts) if self.cost_horizon == "myopic" else discounts
        # V-trace for the reward critic and for the cost critic, with the same importance weights
        (value_targets, advantages), (cost_value_targets, cost_advantages) = (
            semi_mdp_vtrace(
                signal,
                estimates.detach().cpu().numpy().reshape(n_steps, n_trajectories),
                batch["episode_starts"],
                critic_discounts,
                bootstrap.cpu().numpy().flatten(),
                batch["last_dones"],
                **trace_options,  # type: ignore[arg-type]
            )
            for signal, estimates, critic_discounts, bootstrap in (
                (rewards, values, discounts, last_values),
                (costs, cost_values, cost_discounts, last_cost_values),
            )
        )

        def as_tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array.reshape(-1), device=self.device)

        samples = VTraceSamples(
            old_values=values.detach(),
            old_cost_values=cost_values.detach(),
            old_skip_log_prob=as_tensor(behaviour_skip_log_prob),
            advantages=as_tensor(advantages),
            returns=as_tensor(value_targets),
            cost_advantages=as_tensor(cost_advantages),
            cost_returns=as_tensor(cost_value_targets),
        )
        # Without clip_range no ratio is clipped (V-trace truncates the importance weights), so it is unused
        coefficients = self._loss_coefficients(
            0.0 if self.clip_range is None else self.clip_range,
            factored=self.factored_policy_loss,
            lagrangian_scale=self.lagrangian_scale,
        )
        old_action_log_prob = as_tensor(behaviour_action_log_prob)
        losses = LossLog()
        grad_norms = []
        for epoch in range(self.n_epochs):
            if epoch > 0:
                values, cost_values, skip_log_prob, action_log_prob, skip_entropy, action_entropy = evaluate()
            if self.clip_range is None:
                loss = lazy_policy_gradient_loss(
                    skip_log_prob,
                    action_log_prob,
                    skip_entropy,
                    action_entropy,
                    values,
                    cost_values,
                    samples.advantages,
                    samples.cost_advantages,
                    samples.returns,
                    samples.cost_returns,
                    self.alpha,
                    coefficients,
                )
            else:
                loss = lazy_ppo_loss(
                    samples,
                    old_action_log_prob,
                    skip_log_prob,
                    action_log_prob,
                    skip_entropy,
                    action_entropy,
                    values,
                    cost_values,
                    self.alpha,
                    coefficients,
                )
            losses.add(loss)
            self.policy.optimizer.zero_grad()
            loss.loss.backward()
            grad_norms.append(float(th.nn.utils.clip_grad_norm_(self.trainable_parameters(), self.max_grad_norm)))
            self.policy.optimizer.step()
            self._n_gradient_steps += 1
        self._n_updates += 1

        self.lagrangian_callback.record_decisions(primitive_steps.reshape(-1), batch["deployed_skips"])
        if self.lagrangian_callback.maybe_update(self._n_updates):
            self.logger.record("lazyact/alpha_skip_ratio", self.lagrangian_callback.last_skip_ratio)

        lag = self._n_updates - np.array([rollout["policy_version"] for rollout in rollouts])
        self.logger.record("train/policy_loss", float(np.mean(losses.policy_losses)))
        self.logger.record("train/value_loss", float(np.mean(losses.value_losses)))
        self.logger.record("train/entropy_loss", float(np.mean(losses.entropy_losses)))
        self.logger.record("train/skip_entropy_loss", float(np.mean(losses.skip_entropy_losses)))
        self.logger.record("train/skip_ent_coef", coefficients.skip_ent_coef)
        self.logger.record("train/grad_norm", float(np.mean(grad_norms)))
        if losses.clip_fractions:
            self.logger.record("train/clip_fraction", float(np.mean(losses.clip_fractions)))
        self.logger.record("train/mean_importance_weight", float(np.exp(log_rhos).mean()))
        self.logger.record("train/policy_lag", float(lag.mean()))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self._record_lazyact(primitive_steps.reshape(-1), losses.cost_value_losses)

    def _stack_rollouts(self, rollouts: list[dict[str, Any]]) -> dict[str, Any]:
        """Join actor rollouts along the trajectory axis (and offset their truncation indices)."""
        batch: dict[str, Any] = {
            name: concatenate_observations([rollout[name] for rollout in rollouts], axis=1) for name in TRAJECTORY_FIELDS
        }
        batch["last_observations"] = concatenate_observations([rollout["last_observations"] for rollout in rollouts], axis=0)
        batch["last_dones"] = np.concatenate([rollout["last_dones"] for rollout in rollouts])
        indices, observations, offset = [], [], 0
        for rollout in rollouts:
            index = rollout["truncation_index"].copy()
            if len(index) > 0:
                index[:, 1] += offset
                indices.append(index)
                observations.append(rollout["truncation_observations"])
            offset += rollout["rewards"].shape[1]
        batch["truncation_index"] = np.concatenate(indices) if indices else np.zeros((0, 2), dtype=np.int64)
        batch["truncation_observations"] = concatenate_observations(observations, axis=0) if observations else None
        return batch

    def _dump_logs(self) -> None:
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        if self.ep_info_buffer is not None and len(self.ep_info_buffer) > 0:
            self.logger.record("rollout/ep_rew_mean", safe_mean([info["r"] for info in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([info["l"] for info in self.ep_info_buffer]))
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.record("time/actor_restarts", self.actor_restarts)
        self.logger.dump(step=self.num_timesteps)

    # ------------------------------------------------------------------ loading and conversion
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfLazyIMPALA],
        path: str,
        env: str | Callable[..., gym.Env] | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfLazyIMPALA:
        """
        Load a LazyIMPALA model (see SB3's ``load``), with alpha and every counter as saved. The env is the saved
        env id (or callable) unless ``env`` gives another one with the same spaces.

        :param path: The zip
        :param env: Env id or env callable to train on (default: the saved one)
        :param device: Device of the learner
        :param custom_objects: See SB3's ``load``
        :param print_system_info: See SB3's ``load``
        :param force_reset: See SB3's ``load``
        :return: The model
        :raises ValueError: for a file that is not a LazyIMPALA model, or an env whose spaces differ
        """
        from sb3_lazyact.ppo.lazy_ppo import read_model_data

        data = read_model_data(path, device=device, custom_objects=custom_objects)
        if "vtrace_rho_bar" not in data:
            raise ValueError(
                f"{path} is not a LazyIMPALA model (it has no V-trace settings); LazyPPO models load with LazyPPO.load"
            )
        model = super().load(
            path,
            env=None,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if env is not None:
            model.env_id = env
        if model.env_id is not None:
            local_env = model._make_env(1, model.seed)
            for name in ("observation_space", "action_space"):
                if getattr(local_env, name) != getattr(model, name):
                    saved, given = getattr(model, name), getattr(local_env, name)
                    raise ValueError(f"{name} mismatch: the saved model has {saved} but the env has {given}")
            model.set_env(local_env, force_reset=force_reset)
        return model  # type: ignore[return-value]

    @classmethod
    def from_ppo(
        cls: type[SelfLazyIMPALA],
        ppo_model: "PPO | str",
        env: str | Callable[..., gym.Env],
        max_skip: int = 9,
        target_skip_ratio: float = 0.0,
        device: th.device | str = "auto",
        **kwargs: Any,
    ) -> SelfLazyIMPALA:
        """
        Build a LazyIMPALA from a pre-trained SB3 PPO (as :meth:`sb3_lazyact.LazyPPO.from_ppo`: features and MLP
        extractors, reward value head and action head copied, the skip head at the target's maximum-entropy
        ``pi_k``, the cost head at zero), ready for constrained fine-tuning. ``gamma`` defaults to the PPO's;
        ``kwargs`` pass any other LazyIMPALA argument.

        :param ppo_model: A PPO model or the path of its zip
        :param env: Env id or env callable (the PPO's env, without LazyActWrapper)
        :param max_skip: K
        :param target_skip_ratio: eps
        :param device: Device
        :return: The LazyIMPALA model
        """
        from sb3_lazyact.ppo.lazy_ppo import _PPO_TO_LAZY_POLICY, copy_ppo_weights

        if isinstance(ppo_model, str) or hasattr(ppo_model, "__fspath__"):
            ppo_model = PPO.load(ppo_model, device=device)
        if not isinstance(ppo_model, PPO):
            raise TypeError(f"ppo_model must be a stable_baselines3 PPO (or the path of one), got {type(ppo_model).__name__}")
        policy_name = _PPO_TO_LAZY_POLICY.get(type(ppo_model.policy))
        if policy_name is None:
            raise TypeError(
                f"unsupported PPO policy class {type(ppo_model.policy).__name__}: expected one of Mlp/Cnn/MultiInput"
            )
        if ppo_model.use_sde:
            raise ValueError(
                "the PPO uses gSDE (use_sde=True), which LazyIMPALA's actors do not support: convert it with "
                "LazyPPO.from_ppo, or pre-train the PPO with use_sde=False"
            )
        policy_kwargs = dict(ppo_model.policy_kwargs)
        policy_kwargs.update(kwargs.pop("policy_kwargs", None) or {})
        policy_kwargs.setdefault("ortho_init", ppo_model.policy.ortho_init)
        kwargs.setdefault("gamma", ppo_model.gamma)
        model = cls(
            policy_name,
            env,
            max_skip=max_skip,
            target_skip_ratio=target_skip_ratio,
            policy_kwargs=policy_kwargs,
            device=device,
            **kwargs,
        )
        if model.observation_space != ppo_model.observation_space:
            raise ValueError(
                f"observation_space mismatch: the PPO has {ppo_model.observation_space}, the env has {model.observation_space}"
            )
        if composite_action_space(ppo_model.action_space, max_skip) != model.action_space:
            raise ValueError(
                f"action_space mismatch: the PPO acts in {ppo_model.action_space}, the env's LazyAct space is "
                f"{model.action_space}"
            )
        copy_ppo_weights(ppo_model.policy, model.policy)
        model._build_lazy_optimizer()
        return model

    def rollout_worker(self, n_envs: int | None = None, seed: int | None = None) -> LazyRolloutWorker:
        """
        An in-process actor with the learner's current weights (what each Ray actor runs; for tests and the
        experience-generation benchmark).

        :param n_envs: Envs of the worker (default ``envs_per_actor``)
        :param seed: Seed of its envs
        :return: The worker
        """
        worker = LazyRolloutWorker(*self._worker_arguments(self.envs_per_actor if n_envs is None else n_envs, seed))
        worker.set_weights({name: tensor.detach().cpu() for name, tensor in self.policy.state_dict().items()}, self._n_updates)
        return worker
