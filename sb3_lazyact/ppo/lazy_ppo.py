"""LazyPPO: PPO that learns when it may skip running its network (LazyAct, Zhang et al. 2025)."""

import copy
import os
import pickle
import warnings
import zipfile
from collections.abc import Callable
from functools import partial
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.maskable.policies import (
    MaskableActorCriticCnnPolicy,
    MaskableActorCriticPolicy,
    MaskableMultiInputActorCriticPolicy,
)
from sb3_contrib.common.wrappers import ActionMasker
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    EvalCallback,
)
from stable_baselines3.common.env_util import is_wrapped, make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import (
    ActorCriticCnnPolicy,
    ActorCriticPolicy,
    BasePolicy,
    MultiInputActorCriticPolicy,
)
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import FloatSchedule, LinearSchedule, explained_variance, obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecFrameStack, VecNormalize, unwrap_vec_wrapper

from sb3_lazyact.common.buffers import LazyDictRolloutBuffer, LazyRolloutBuffer
from sb3_lazyact.common.distributions import split_composite_space
from sb3_lazyact.common.env_util import evaluation_env_maker, make_lazy_vec_env, record_evaluation_env_maker
from sb3_lazyact.common.evaluation import evaluate_lazy_policy
from sb3_lazyact.common.lagrangian import (
    EVALUATION_SKIP_RATIO_MEASURES,
    SKIP_RATIO_MEASURES,
    LagrangianCallback,
    check_target_skip_ratio,
    resolve_lagrangian_callback,
)
from sb3_lazyact.common.losses import LAGRANGIAN_SCALES, LossLog, lazy_ppo_loss
from sb3_lazyact.common.masks import action_mask_size, get_action_masks, is_masking_supported
from sb3_lazyact.common.policies import LazyActorCriticPolicy, check_sde_action, default_skip_initialisation
from sb3_lazyact.common.semi_mdp import (
    bootstrap_truncation,
    converted_rollout,
    decision_cost,
    decisions_at_target,
    rollout_batch_size,
)
from sb3_lazyact.common.training import (
    LazyAlgorithmMixin,
    PrimitiveStepProgressBar,
    callbacks_as_list,
    legacy_settings,
    on_policy_arguments,
    walk_callbacks,
)
from sb3_lazyact.common.validation import (
    check_choice,
    check_finite_step,
    check_int_at_least,
    check_lazy_settings,
    check_lr_decay,
    check_ppo_arguments,
)
from sb3_lazyact.common.wrappers import (
    LAZYACT_INFO_KEY,
    LazyActWrapper,
    check_gamma,
    check_max_skip,
    composite_action_space,
)
from sb3_lazyact.ppo.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

SelfLazyPPO = TypeVar("SelfLazyPPO", bound="LazyPPO")

LAZY_VEC_CHECK_NAN_HINT = "train on stable_baselines3.common.vec_env.VecCheckNan(make_lazy_vec_env(...), raise_exception=True)"

# Arguments a LazyPPO takes over from the PPO it starts from (from_ppo), unless overridden; n_steps and batch_size
# are converted from primitive steps to decisions
PPO_INHERITED_ARGUMENTS = (
    "gamma",
    "gae_lambda",
    "n_epochs",
    "learning_rate",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "use_sde",
    "sde_sample_freq",
)

# SB3 PPO's defaults, in primitive steps; LazyPPO's defaults are these converted to decisions at the target
SB3_PPO_N_STEPS = 2048
SB3_PPO_BATCH_SIZE = 64

# from_ppo's skip entropy coefficient unless one is passed: no penalty at the start of fine-tuning, -0.01 at its end,
# so the sampled pi_k concentrates on the length the deployed (deterministic) policy takes. Measured against 0.0 in
# benchmarks/results/constraint_skip_entropy_anneal_weak_*.md and the frontier (README, "Concentrating pi_k"). At
# target 0 it is 0.0: there is no constraint to align the deployed policy with, the skip head starts concentrated
# (P(k = 0) = 0.99), and the penalty cost 2 of 10 seeds their score there (benchmarks/results/cartpole_finetune.md
# at commit d7b0cac; the committed table is the re-run without it)
FROM_PPO_SKIP_ENT_COEF_START = 0.0
FROM_PPO_SKIP_ENT_COEF_END = -0.01


def from_ppo_skip_ent_coef(target_skip_ratio: float) -> float | LinearSchedule:
    """
    :param target_skip_ratio: eps of the conversion (checked by the caller)
    :return: The skip entropy coefficient :meth:`LazyPPO.from_ppo` uses unless ``skip_ent_coef`` is passed:
        ``LinearSchedule(0.0, -0.01, 1.0)`` of the progress remaining where ``target_skip_ratio > 0``, and 0.0 at
        target 0 (no constraint, nothing to concentrate ``pi_k`` for)
    """
    if target_skip_ratio == 0.0:
        return 0.0
    return LinearSchedule(FROM_PPO_SKIP_ENT_COEF_START, FROM_PPO_SKIP_ENT_COEF_END, 1.0)


_PPO_TO_LAZY_POLICY: dict[type[BasePolicy], str] = {
    ActorCriticPolicy: "MlpPolicy",
    ActorCriticCnnPolicy: "CnnPolicy",
    MultiInputActorCriticPolicy: "MultiInputPolicy",
    MaskableActorCriticPolicy: "MlpPolicy",
    MaskableActorCriticCnnPolicy: "CnnPolicy",
    MaskableMultiInputActorCriticPolicy: "MultiInputPolicy",
}
_MASKABLE_POLICIES = (MaskableActorCriticPolicy, MaskableActorCriticCnnPolicy, MaskableMultiInputActorCriticPolicy)


def _unwrapped_description(env: VecEnv) -> str:
    return (
        "every env of the VecEnv must be wrapped in LazyActWrapper (Monitor inside it). Build one with "
        "sb3_lazyact.make_lazy_vec_env(env_id, n_envs=..., max_skip=..., gamma=...), or wrap each env as "
        "LazyActWrapper(Monitor(gym.make(env_id)), max_skip=..., gamma=...) before vectorising"
    )


class LazyPPO(LazyAlgorithmMixin, OnPolicyAlgorithm):
    """
    Proximal Policy Optimization with LazyAct: at each decision state the policy picks a skip length
    ``k in {0..max_skip}`` and an action conditioned on it; the action is repeated ``k + 1`` times and no
    network runs on the ``k`` states in between. A Lagrange multiplier alpha (see
    :class:`sb3_lazyact.LagrangianCallback`) enforces ``skip_ratio >= target_skip_ratio``.

    Paper: Zhang, Chen, Deng, Feng, "LazyAct", PLoS ONE 20(2): e0318778 (2025).

    The default multiplier is meant to need no tuning per task (every setting below is in units that do not depend
    on the task or the batch settings): the skip head starts at the target (the maximum-entropy ``pi_k`` whose skip
    ratio is eps), the reward advantage is standardised before alpha weighs the cost (in inferences) against it,
    and alpha is a PI controller (``alpha_kp`` 2, integral gain ``alpha_lr`` 2 per rollout) on the skip ratio of the deployed
    policy's skip lengths (``alpha_measure="deployed"``, the rounded expected skip length, ``deterministic_skip="mean"``)
    that holds it in ``[eps, eps + 0.05]`` (``skip_ratio_tolerance``). The README's constraint section gives the
    measurements behind these choices and where they fall short.

    Units: ``total_timesteps`` (``learn``) and ``num_timesteps`` count primitive environment steps, as in
    plain PPO. ``n_steps`` counts *decisions* per env per rollout (each decision spans 1 to
    ``max_skip + 1`` primitive steps). ``_num_decisions`` counts decisions (network inferences).

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, MultiInputPolicy)
    :param env: Env id, gymnasium env or VecEnv. An id or a plain env is wrapped for you
        (``Monitor`` inside :class:`sb3_lazyact.LazyActWrapper`, with ``max_skip`` and ``gamma``); a VecEnv
        must already be made of LazyAct-wrapped envs (:func:`sb3_lazyact.make_lazy_vec_env`).
    :param max_skip: K, the largest skip length
    :param target_skip_ratio: eps, the skip ratio to reach at least, in ``[0, K / (K + 1))``. 0 makes
        training unconstrained (alpha stays 0).
    :param alpha_lr: eta, the step size (integral gain) of the multiplier: per rollout at unit error with
        ``alpha_per_rollout``, else per adjustment
    :param alpha_update_interval: Gradient steps between two multiplier adjustments (the paper: 100); with
        ``alpha_per_rollout``, a rollout of fewer gradient steps is adjusted once
    :param initial_alpha: Starting value of alpha
    :param alpha_kp: Proportional gain; with ``alpha_kp`` or ``alpha_kd`` > 0 the multiplier is a PID Lagrangian
        (:class:`sb3_lazyact.common.lagrangian.PIDLagrangianCallback`) whose integral gain is ``alpha_lr``
    :param alpha_kd: Derivative gain of the PID Lagrangian
    :param alpha_per_rollout: Scale each adjustment by ``alpha_update_interval / G`` (G the gradient steps of a
        rollout; one adjustment of scale 1 per rollout when G < ``alpha_update_interval``), so that alpha moves
        ``alpha_lr * (eps - SR)`` per rollout whatever the batch settings (see :class:`sb3_lazyact.LagrangianCallback`)
    :param skip_ratio_tolerance: Hold the skip ratio in ``[eps, eps + skip_ratio_tolerance]``, with one multiplier per
        edge (see :class:`sb3_lazyact.LagrangianCallback`): above the band alpha goes negative and skipping costs
        reward (None: the one-sided constraint ``SR >= eps``)
    :param alpha_measure: The skip ratio the multiplier acts on: ``"sampled"`` (the training policy's),
        ``"deployed"`` (that of the deterministic policy's skip lengths at the same decision states), ``"evaluation"``
        (that of episodes played by the deployed policy itself in a new copy of the env, see ``alpha_eval_env``) or
        ``"calibrated"`` (``"deployed"`` plus the running offset between the two, as LazyMAPPO's default; see
        :class:`sb3_lazyact.LagrangianCallback`). The deployed policy reaches its own states, which the sampled one
        does not: where skipping is easier there (a pendulum held upright), ``"deployed"`` underestimates the
        deployed ratio
    :param alpha_eval_env: Where ``"evaluation"`` and ``"calibrated"`` play their episodes: an env id or a function
        returning a new raw gymnasium env (no LazyActWrapper; ``Monitor`` is added). None (default): a new copy of the
        training env's env where it records how to build one (a VecEnv built by
        :func:`sb3_lazyact.make_lazy_vec_env`, or an env id given as ``env``). Not saved with the model (as the env
        is not): pass it again to ``load`` where it is needed
    :param alpha_eval_episodes: Episodes played before each adjustment with ``"evaluation"`` or ``"calibrated"``;
        None (default) plays them on a budget of ``EVAL_STEP_FRACTION`` (10 %, :mod:`sb3_lazyact.common.training`)
        of the primitive steps trained, in whole episodes of the length last measured. The resets are seeded from
        ``seed`` and ``num_timesteps``
    :param cost_type: ``"ratio"``: cost per decision ``1 - (1 - eps) * n`` (zero on average exactly at the
        target, neutral to episode length); ``"constant"``: 1 per decision (the authors' form)
    :param cost_horizon: ``"discounted"``: the cost critic sums future decision costs with ``gamma^n``, like the
        reward critic; ``"myopic"``: each decision is charged only its own cost (cost advantage
        ``c_t - C(s_t)``), so ending an episode never saves cost
    :param lagrangian_callback: Your own multiplier callback; by default one is built from the arguments above
    :param skip_ent_coef: Entropy coefficient of the skip distribution: a float (> 0 rewards the entropy of
        ``pi_k``, < 0 penalises it, so that ``pi_k`` concentrates on one length per state) or a schedule of the
        progress remaining (e.g. SB3's ``LinearSchedule(0.0, -0.03, 1.0)``: no penalty at the start of ``learn``,
        -0.03 at its end), evaluated once per ``train()``
    :param cost_vf_coef: Coefficient of the cost-critic loss
    :param trainable: ``"all"`` trains every parameter; ``"heads"`` only the skip head, the action head
        (and ``log_std``), the reward and the cost value heads, freezing the features extractor and the MLP
        extractor (used to fine-tune a pre-trained PPO, see :meth:`from_ppo`)
    :param factored_policy_loss: Clip the two factors of ``pi(k, a | s) = pi_k(k | s) pi_a(a | s, k)`` separately,
        the skip factor with the Lagrangian advantage ``(A_R - alpha A_C) / (1 + alpha)`` and the action factor
        with the reward advantage ``A_R`` alone (the decision cost does not depend on a given k, so its
        advantage only adds variance to the action's gradient). False: one clipped ratio of the joint
        probability with the Lagrangian advantage (the LazyAct paper's form)
    :param lagrangian_scale: The units in which alpha weighs the cost against the reward in
        ``(A_R - alpha A_C) / (1 + |alpha|)``: ``"reward"`` (default) standardises the reward advantage over each
        mini-batch and leaves the cost in inferences, so that alpha is the price of an inference in reward standard
        deviations on every task; ``"both"`` standardises the cost advantage too (it then pushes every state to skip
        once the skip lengths barely vary: a score collapse on CartPole at eps 0.8); ``"none"`` uses the raw
        advantages (see :func:`sb3_lazyact.common.losses.lagrangian_advantage`)
    :param skip_lr_scale: The skip head learns with ``skip_lr_scale`` times the learning rate (its gradient carries
        a weaker signal than the action head's: the effect of a skip length shows only in later rewards)
    :param skip_lr_decay: Anneal the skip head's learning rate over the last fraction ``f`` of each ``learn()``
        call: constant over its first ``1 - f``, then falling linearly to 0 at the call's end (see
        :attr:`~sb3_lazyact.common.training.LazyAlgorithmMixin.skip_lr_factor`; at target 0 it stays constant).
        ``False`` (default) is ``f = 0``, a constant rate, at which every committed LazyPPO benchmark was measured;
        ``True`` is ``f = 1``; a float in ``[0, 1]`` gives ``f``. Measured on LazyMAPPO only (see
        :class:`sb3_lazyact.LazyMAPPO`)
    :param lr_decay: Anneal the learning rate of every parameter (on top of the ``learning_rate`` schedule) over the
        last fraction ``f`` of each ``learn()`` call, as ``skip_lr_decay`` anneals the skip head's (see
        :attr:`~sb3_lazyact.common.training.LazyAlgorithmMixin.lr_factor`; at target 0 it stays constant). ``False``
        (default) is ``f = 0``; measured on LazyMAPPO only (whose default is ``0.2``)
    :param n_steps: Decisions per env per rollout; default SB3 PPO's 2048 primitive steps converted to decisions at
        the target, ``round(2048 * (1 - eps))`` (see :func:`~sb3_lazyact.common.semi_mdp.decisions_at_target`), so
        that at eps 0 a LazyPPO collects the rollouts of SB3's default PPO
    :param batch_size: Decisions per mini-batch; default SB3 PPO's 64 scaled the same way (at least 2)
    :param use_sde: gSDE for a continuous action (SB3's generalised state-dependent exploration, see
        :class:`~sb3_lazyact.common.policies.LazyActorCriticPolicy`); the skip length stays categorical
    :param sde_sample_freq: Draw a new exploration matrix every ``sde_sample_freq`` decisions per env (SB3's counts
        primitive steps; a held action is not re-sampled anyway); -1 (or any value <= 0, as in SB3): only at the start
        of each rollout
    (the other parameters are those of SB3's ``PPO``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[assignment]
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: LazyActorCriticPolicy  # type: ignore[assignment]
    rollout_buffer: LazyRolloutBuffer  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[LazyActorCriticPolicy],
        env: GymEnv | str,
        max_skip: int = 9,
        target_skip_ratio: float = 0.0,
        alpha_lr: float = 2.0,
        alpha_update_interval: int = 100,
        initial_alpha: float = 0.0,
        alpha_kp: float = 2.0,
        alpha_kd: float = 0.0,
        alpha_per_rollout: bool = True,
        skip_ratio_tolerance: float | None = 0.05,
        alpha_measure: str = "deployed",
        alpha_eval_env: str | Callable[[], gym.Env] | None = None,
        alpha_eval_episodes: int | None = None,
        cost_type: str = "ratio",
        cost_horizon: str = "myopic",
        lagrangian_callback: LagrangianCallback | None = None,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int | None = None,
        batch_size: int | None = None,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = None,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        skip_ent_coef: float | Schedule = 0.0,
        vf_coef: float = 0.5,
        cost_vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        target_kl: float | None = None,
        trainable: str = "all",
        factored_policy_loss: bool = True,
        lagrangian_scale: str = "reward",
        skip_lr_scale: float = 1.0,
        skip_lr_decay: bool | float = False,
        lr_decay: bool | float = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if env is None and _init_setup_model:
            raise ValueError(
                "env must be an env id, a gymnasium.Env or a LazyAct VecEnv, got None (env=None is only for "
                "LazyPPO.load, which gives the model its env afterwards; to load without an env use LazyPPO.load(path))"
            )
        self.max_skip = check_max_skip(max_skip)
        gamma = check_gamma(gamma)
        self.cost_type, self.cost_horizon, self.trainable, self.skip_lr_scale = check_lazy_settings(
            cost_type, cost_horizon, trainable, skip_lr_scale
        )
        self.skip_lr_decay = check_lr_decay("skip_lr_decay", skip_lr_decay)
        self.lr_decay = check_lr_decay("lr_decay", lr_decay)
        check_ppo_arguments(
            learning_rate=learning_rate,
            n_epochs=n_epochs,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=clip_range_vf,
            ent_coef=ent_coef,
            skip_ent_coef=skip_ent_coef,
            vf_coef=vf_coef,
            cost_vf_coef=cost_vf_coef,
            max_grad_norm=max_grad_norm,
            target_kl=target_kl,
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
            per_rollout=alpha_per_rollout,
            tolerance=skip_ratio_tolerance,
            measure=alpha_measure,
            allowed_measures=SKIP_RATIO_MEASURES,
        )
        if alpha_eval_env is not None and not isinstance(alpha_eval_env, str) and not callable(alpha_eval_env):
            raise TypeError(
                "alpha_eval_env must be an env id, a function returning a gymnasium env, or None, "
                f"got {type(alpha_eval_env).__name__}"
            )
        if alpha_eval_episodes is not None:
            check_int_at_least("alpha_eval_episodes", alpha_eval_episodes, 1, "evaluation episodes per adjustment, or None")
        self.alpha_eval_env = alpha_eval_env
        default_n_steps, default_batch_size = decisions_at_target(
            SB3_PPO_N_STEPS, SB3_PPO_BATCH_SIZE, lagrangian_callback.target_skip_ratio
        )
        n_steps = default_n_steps if n_steps is None else n_steps
        batch_size_is_default = batch_size is None
        batch_size = default_batch_size if batch_size is None else batch_size
        # As in SB3's PPO: advantage normalisation needs two samples per mini-batch
        if normalize_advantage:
            check_int_at_least("batch_size", batch_size, 2, "decisions per mini-batch; 1 only with normalize_advantage=False")
        else:
            check_int_at_least("batch_size", batch_size, 1, "decisions per mini-batch")
        check_int_at_least("n_steps", n_steps, 1, "decisions per env per rollout")
        if not isinstance(use_sde, (bool, np.bool_)):
            raise TypeError(f"use_sde must be a bool, got {use_sde!r}")
        if isinstance(sde_sample_freq, bool) or not isinstance(sde_sample_freq, (int, np.integer)):
            raise TypeError(
                f"sde_sample_freq must be an int (decisions between two gSDE noise draws; <= 0: once per rollout, as in "
                f"SB3), got {sde_sample_freq!r}"
            )
        self.lagrangian_callback = lagrangian_callback
        self.factored_policy_loss = factored_policy_loss
        self.lagrangian_scale = check_choice("lagrangian_scale", lagrangian_scale, LAGRANGIAN_SCALES)

        if env is not None and _init_setup_model:
            env = self.make_lazy_env(env, self.max_skip, gamma)
            # before SB3's own check, whose message names neither use_sde nor the action space
            check_sde_action(use_sde, split_composite_space(env.action_space)[1])
            if batch_size_is_default:
                batch_size = rollout_batch_size(batch_size, n_steps, env.num_envs)
        if isinstance(policy, str) or (isinstance(policy, type) and issubclass(policy, LazyActorCriticPolicy)):
            policy_kwargs = default_skip_initialisation(policy_kwargs, lagrangian_callback.target_skip_ratio)

        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            supported_action_spaces=(spaces.MultiDiscrete, spaces.Box),
            **on_policy_arguments(locals()),
        )
        self._init_lazy_settings(locals())
        self._init_evaluation_budget(alpha_eval_episodes)
        if self.env is not None:
            self._check_evaluation_env()
        self.clip_range_vf = clip_range_vf
        self.target_kl = target_kl
        if self.env is not None:
            buffer_size = self.env.num_envs * self.n_steps
            if buffer_size % batch_size > 0:
                warnings.warn(
                    f"You have specified a mini-batch size of {batch_size}, but the rollout buffer holds "
                    f"n_steps * n_envs = {buffer_size} decisions: the last mini-batch of each epoch is truncated."
                )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ environment handling
    @staticmethod
    def make_lazy_env(env: GymEnv | str, max_skip: int, gamma: float) -> VecEnv:
        """
        Return a VecEnv of LazyAct-wrapped envs: an id or a plain env is wrapped (``Monitor`` inside
        ``LazyActWrapper``); a VecEnv or an already wrapped env is checked against ``max_skip`` and ``gamma``.

        :param env: Env id, gymnasium env or VecEnv
        :param max_skip: Expected K
        :param gamma: Expected discount inside a decision
        :return: A VecEnv ready for LazyPPO
        """
        env_id = env if isinstance(env, str) else None
        if isinstance(env, str):
            env = gym.make(env)
        if not isinstance(env, VecEnv):
            if not isinstance(env, gym.Env):
                raise TypeError(f"env must be an env id, a gymnasium.Env or a VecEnv, got {type(env).__name__}")
            if not is_wrapped(env, LazyActWrapper):
                if not is_wrapped(env, Monitor):
                    env = Monitor(env)
                env = LazyActWrapper(env, max_skip=max_skip, gamma=gamma)
            wrapped_env = env
            env = DummyVecEnv([lambda: wrapped_env])
            if env_id is not None:
                maker = partial(make_lazy_vec_env, env_id, n_envs=1, max_skip=max_skip, gamma=gamma, lazy_wrapper=False)
                record_evaluation_env_maker(env, maker)
        LazyPPO.check_lazy_vec_env(env, max_skip, gamma)
        return env

    @staticmethod
    def check_lazy_vec_env(env: VecEnv, max_skip: int, gamma: float) -> None:
        """
        Check that every env of ``env`` is wrapped in a LazyActWrapper with this ``max_skip`` and ``gamma``.

        :param env: The VecEnv
        :param max_skip: Expected K
        :param gamma: Expected discount inside a decision
        :raises ValueError: naming the mismatch and how to build the right env; also for a ``VecNormalize`` that
            normalises rewards (its running return uses one scalar gamma per decision, wrong when a decision spans
            several primitive steps) and a ``VecFrameStack`` (it would stack decisions, not frames)
        """
        normalizer = unwrap_vec_wrapper(env, VecNormalize)
        if isinstance(normalizer, VecNormalize) and normalizer.norm_reward:
            raise ValueError(
                "env is wrapped in VecNormalize(norm_reward=True), which discounts its running return with one gamma "
                "per decision; LazyAct decisions span 1..max_skip+1 primitive steps, so rewards would be scaled wrongly. "
                "Use VecNormalize(venv, norm_obs=True, norm_reward=False)"
            )
        if unwrap_vec_wrapper(env, VecFrameStack) is not None:
            raise ValueError(
                "env is wrapped in VecFrameStack, which would stack decisions, not frames: LazyAct repeats actions "
                "inside each env. Stack frames per primitive step inside the wrapper instead: "
                "make_lazy_vec_env(env_id, ..., frame_stack=4)"
            )
        wrapped = env.env_is_wrapped(LazyActWrapper)
        if not all(wrapped):
            raise ValueError(
                f"env is a {type(env).__name__} whose envs are not all LazyAct-wrapped: " + _unwrapped_description(env)
            )
        monitor_inside = env.get_attr("monitor_inside")
        monitored = env.env_is_wrapped(Monitor)
        if any(is_monitored and not inside for is_monitored, inside in zip(monitored, monitor_inside, strict=True)):
            raise ValueError(
                "env has a Monitor outside its LazyActWrapper: its episode statistics would count decisions as "
                "episode length and sum discounted decision rewards. Put the Monitor inside: "
                "LazyActWrapper(Monitor(gym.make(env_id)), max_skip=..., gamma=...), as make_lazy_vec_env does"
            )
        if not any(monitored):
            warnings.warn(
                "env has no Monitor inside its LazyActWrapper, so rollout/ep_rew_mean and rollout/ep_len_mean will "
                "not be logged; build it with sb3_lazyact.make_lazy_vec_env or wrap each env as "
                "LazyActWrapper(Monitor(env), ...)",
                UserWarning,
                stacklevel=3,
            )
        env_skips = env.get_attr("max_skip")
        if any(k != max_skip for k in env_skips):
            raise ValueError(
                f"max_skip mismatch: the model has max_skip={max_skip} but the env's LazyActWrapper has "
                f"max_skip={sorted(set(env_skips))}; build the env with the model's max_skip"
            )
        env_gammas = env.get_attr("gamma")
        if any(not np.isclose(g, gamma) for g in env_gammas):
            raise ValueError(
                f"gamma mismatch: the model has gamma={gamma} but the env's LazyActWrapper discounts rewards inside a "
                f"decision with gamma={sorted(set(env_gammas))}; build the env with the model's gamma"
            )
        masked_inside = env.get_attr("uses_action_masks")
        if any(outer and not inside for outer, inside in zip(env.env_is_wrapped(ActionMasker), masked_inside, strict=True)):
            raise ValueError(
                "env has an ActionMasker outside its LazyActWrapper, so the wrapper cannot check the mask before each "
                "repeated step (an action that became invalid would reach the env). Put the ActionMasker inside: "
                "LazyActWrapper(Monitor(ActionMasker(env, mask_fn)), max_skip=..., gamma=...), e.g. "
                "make_lazy_vec_env(env_id, ..., wrapper_class=ActionMasker, wrapper_kwargs=dict(action_mask_fn=mask_fn))"
            )

    def _check_evaluation_env(self) -> None:
        """
        :raises ValueError: where the multiplier's measure plays evaluation episodes and there is no env to play them in
        """
        if self.lagrangian_callback.measure not in EVALUATION_SKIP_RATIO_MEASURES:
            return
        if self.alpha_eval_env is None and evaluation_env_maker(self.env) is None:
            raise ValueError(
                f"alpha_measure={self.lagrangian_callback.measure!r} plays episodes of the deployed policy in a new copy "
                f"of the env, and the env (a {type(self.env).__name__}) does not say how to build one: pass "
                "alpha_eval_env=<env id or a function returning the raw gymnasium env>, or build the env with "
                "sb3_lazyact.make_lazy_vec_env"
            )

    def _evaluation_vec_env(self, seed: int) -> VecEnv:
        """
        :param seed: Seed of the env's resets
        :return: A new one-env VecEnv of the raw env (no LazyActWrapper) for the multiplier's evaluation episodes
        """
        if self.alpha_eval_env is not None:
            return make_vec_env(self.alpha_eval_env, n_envs=1, seed=seed)
        self._check_evaluation_env()
        maker = evaluation_env_maker(self.env)
        assert maker is not None
        return maker(seed=seed)

    def _play_deployed_episodes(self, n_episodes: int, seed: int) -> dict[str, Any]:
        """
        Play episodes with the deployed policy in a new copy of the env (see ``alpha_eval_env``), with
        :func:`sb3_lazyact.evaluate_lazy_policy` (the observation normalisation of a ``VecNormalize`` training env
        applied, frozen).

        :param n_episodes: Episodes to play
        :param seed: Seed of their resets
        :return: ``evaluate_lazy_policy``'s result, with the episode lengths
        """
        env = self._evaluation_vec_env(seed)
        try:
            return evaluate_lazy_policy(self, env, n_eval_episodes=n_episodes, count_flops=False, return_episode_rewards=True)
        finally:
            env.close()

    def _excluded_save_params(self) -> list[str]:
        # the evaluation env, like the training env, is not saved
        return [*super()._excluded_save_params(), "alpha_eval_env"]

    def _wrap_env_for_model(self, env: GymEnv) -> VecEnv:
        return self.make_lazy_env(env, self.max_skip, self.gamma)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Set a new environment (wrapped for LazyAct if needed, see :meth:`make_lazy_env`).

        :param env: The environment
        :param force_reset: Force a reset before the next ``learn``
        """
        super().set_env(self._wrap_env_for_model(env), force_reset=force_reset)

    # ------------------------------------------------------------------ model
    def _setup_model(self) -> None:
        if self.env is not None:
            self.check_lazy_vec_env(self.env, self.max_skip, self.gamma)
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        buffer_cls = LazyDictRolloutBuffer if isinstance(self.observation_space, spaces.Dict) else LazyRolloutBuffer
        _, inner_action_space = split_composite_space(self.action_space)
        self.rollout_buffer = buffer_cls(  # type: ignore[assignment]
            self.n_steps,
            self.observation_space,  # type: ignore[arg-type]
            self.action_space,
            device=self.device,
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            action_mask_size=None if isinstance(inner_action_space, spaces.Box) else action_mask_size(inner_action_space),
        )
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, use_sde=self.use_sde, **self.policy_kwargs
        )
        if not isinstance(self.policy, LazyActorCriticPolicy):
            raise TypeError(f"policy must be a LazyActorCriticPolicy, got {type(self.policy).__name__}")
        if self.policy.max_skip != self.max_skip:
            raise ValueError(
                f"max_skip mismatch: the model has max_skip={self.max_skip} but its action space {self.action_space} "
                f"encodes max_skip={self.policy.max_skip}"
            )
        self.policy = self.policy.to(self.device)
        self._build_lazy_optimizer()
        self.clip_range = FloatSchedule(self.clip_range)
        if self.clip_range_vf is not None:
            self.clip_range_vf = FloatSchedule(self.clip_range_vf)

    def decision_costs(self, infos: list[dict[str, Any]], primitive_steps: np.ndarray) -> np.ndarray:
        """
        Constraint cost of each decision (see :func:`sb3_lazyact.common.semi_mdp.decision_cost`).

        :param infos: Infos of the VecEnv step (``info["lazyact"]["cost"]`` is the inference spent)
        :param primitive_steps: n of each decision
        :return: ``cost - (1 - eps) * n`` for ``cost_type="ratio"``, ``cost`` for ``"constant"``
        """
        costs = np.array([info[LAZYACT_INFO_KEY]["cost"] for info in infos], dtype=np.float32)
        return decision_cost(costs, primitive_steps.astype(np.float32), self.cost_type, self.target_skip_ratio)

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: LazyRolloutBuffer,
        n_rollout_steps: int,
        use_masking: bool | None = None,
    ) -> bool:
        """
        Collect ``n_rollout_steps`` decisions per env into the rollout buffer.

        Where the envs give action masks (sb3-contrib's ``action_masks()``, read with its ``get_action_masks``) the
        action head is masked at each decision and the masks are stored with it, as in MaskablePPO; the skip head is
        not masked. A repeat that a mask cuts short comes back with the steps actually run (see
        :class:`sb3_lazyact.LazyActWrapper`), so its cost and ``gamma^n`` use that n.

        :param env: The training environment
        :param callback: Callback called at each decision
        :param rollout_buffer: Buffer to fill
        :param n_rollout_steps: Decisions to collect per env
        :param use_masking: Read the envs' action masks; None: the setting of the current ``learn`` call
        :return: False if a callback stopped training
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        # "evaluation" and "calibrated": the deployed policy plays its episodes before the multiplier's adjustment
        # (the callback's on_rollout_start)
        self._measure_deployed_policy_if_due()
        callback.on_rollout_start()
        if use_masking is None:
            use_masking = getattr(self, "_use_masking", True)
        use_masking = bool(use_masking) and is_masking_supported(env)
        action_masks = None
        if self.use_sde:
            self.policy.reset_noise(env.num_envs)

        while n_steps < n_rollout_steps:
            if self.use_sde and self.sde_sample_freq > 0 and n_steps % self.sde_sample_freq == 0:
                # a new exploration matrix every sde_sample_freq decisions, as SB3 draws one every sde_sample_freq steps
                self.policy.reset_noise(env.num_envs)
            with th.no_grad():
                obs_tensor = obs_as_tensor(self._last_obs, self.device)  # type: ignore[arg-type]
                if use_masking:
                    action_masks = get_action_masks(env)
                # deployed_skips (what predict(deterministic=True) would skip here) is read by the multiplier
                # when it measures the deployed skip ratio
                actions, values, cost_values, skip_log_probs, action_log_probs, deployed_skips = (
                    self.policy.forward_with_deployed_skip(obs_tensor, action_masks=action_masks)
                )
                log_probs = skip_log_probs + action_log_probs
            actions = actions.cpu().numpy()
            clipped_actions = actions
            if isinstance(self.action_space, spaces.Box):
                clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high)

            new_obs, rewards, dones, infos = env.step(clipped_actions)
            check_finite_step(new_obs, rewards, self.num_timesteps, LAZY_VEC_CHECK_NAN_HINT)
            primitive_steps = np.array([info[LAZYACT_INFO_KEY]["steps"] for info in infos], dtype=np.int64)
            self.num_timesteps += int(primitive_steps.sum())
            self._num_decisions += env.num_envs
            discounts = (self.gamma**primitive_steps).astype(np.float32)
            costs = self.decision_costs(infos, primitive_steps)

            callback.update_locals(locals())
            if not callback.on_step():
                return False

            self._update_info_buffer(infos, dones)
            n_steps += 1

            # Bootstrap truncated episodes with the values of their last state, discounted by gamma^n
            for idx, done in enumerate(dones):
                if (
                    done
                    and infos[idx].get("terminal_observation") is not None
                    and infos[idx].get("TimeLimit.truncated", False)
                ):
                    terminal_obs = self.policy.obs_to_tensor(infos[idx]["terminal_observation"])[0]
                    with th.no_grad():
                        terminal_value, terminal_cost_value = self.policy.predict_values_and_costs(terminal_obs)  # type: ignore[arg-type]
                    rewards[idx], costs[idx] = bootstrap_truncation(
                        rewards[idx],
                        costs[idx],
                        discounts[idx],
                        terminal_value[0].item(),
                        terminal_cost_value[0].item(),
                        self.cost_horizon,
                    )

            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                values,
                log_probs,
                cost=costs,
                cost_value=cost_values,
                discount=discounts,
                primitive_steps=primitive_steps,
                skip_log_prob=skip_log_probs,
                action_masks=action_masks,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        with th.no_grad():
            values, cost_values = self.policy.predict_values_and_costs(obs_as_tensor(new_obs, self.device))  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(
            last_values=values, dones=dones, last_cost_values=cost_values, myopic_cost=self.cost_horizon == "myopic"
        )

        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def train(self) -> None:
        """Update the policy and both critics on the rollout buffer (:func:`~sb3_lazyact.common.losses.lazy_ppo_loss`)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        coefficients = self._loss_coefficients(
            clip_range,
            factored=self.factored_policy_loss,
            lagrangian_scale=self.lagrangian_scale,
            clip_range_vf=clip_range_vf,
        )
        alpha = self.alpha

        losses = LossLog()
        approx_kl_divs: list[float] = []
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs = []
            for rollout_data in self.rollout_buffer.get(self.batch_size):
                if self.use_sde:
                    # as SB3's PPO: re-draw the exploration matrix, since log_std has changed
                    self.policy.reset_noise(self.batch_size)
                values, cost_values, skip_log_prob, action_log_prob, skip_entropy, action_entropy = (
                    self.policy.evaluate_actions(
                        rollout_data.observations, rollout_data.actions, action_masks=rollout_data.action_masks
                    )
                )
                lazy_loss = lazy_ppo_loss(
                    rollout_data,
                    rollout_data.old_log_prob - rollout_data.old_skip_log_prob,
                    skip_log_prob,
                    action_log_prob,
                    skip_entropy,
                    action_entropy,
                    values.flatten(),
                    cost_values.flatten(),
                    alpha,
                    coefficients,
                    old_log_prob=rollout_data.old_log_prob,
                )
                losses.add(lazy_loss)
                loss = lazy_loss.loss

                with th.no_grad():
                    log_ratio = skip_log_prob + action_log_prob - rollout_data.old_log_prob
                    approx_kl_div = th.mean((th.exp(log_ratio) - 1) - log_ratio).cpu().numpy()
                    approx_kl_divs.append(float(approx_kl_div))
                if self.target_kl is not None and approx_kl_div > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl_div:.2f}")
                    break

                self.policy.optimizer.zero_grad()
                loss.backward()
                th.nn.utils.clip_grad_norm_(self.trainable_parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
                self._n_gradient_steps += 1

            self._n_updates += 1
            if not continue_training:
                break

        explained_var = explained_variance(self.rollout_buffer.values.flatten(), self.rollout_buffer.returns.flatten())
        self.logger.record("train/entropy_loss", np.mean(losses.entropy_losses))
        self.logger.record("train/skip_entropy_loss", np.mean(losses.skip_entropy_losses))
        self.logger.record("train/skip_ent_coef", coefficients.skip_ent_coef)
        self.logger.record("train/policy_gradient_loss", np.mean(losses.policy_losses))
        self.logger.record("train/value_loss", np.mean(losses.value_losses))
        self.logger.record("train/approx_kl", np.mean(approx_kl_divs))
        self.logger.record("train/clip_fraction", np.mean(losses.clip_fractions))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/explained_variance", explained_var)
        if self.policy.log_std is not None:
            self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)
        self._record_lazyact(self.rollout_buffer.primitive_steps.flatten(), losses.cost_value_losses)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        user_callbacks = callbacks_as_list(callback)
        callbacks: list[BaseCallback] = [self.lagrangian_callback]
        callbacks.extend(self._prepare_user_callbacks(user_callbacks))
        if progress_bar:
            callbacks.append(PrimitiveStepProgressBar())
        combined = CallbackList(callbacks)
        combined.init_callback(self)
        return combined

    def _prepare_user_callbacks(self, callbacks: list[BaseCallback]) -> list[BaseCallback]:
        """
        Check the user's callbacks before training starts.

        - The model's own multiplier (``model.lagrangian_callback``) always runs first; passed again (at the
          top level or inside a ``CallbackList``) it is dropped there, so no decision is counted twice.
          Another :class:`LagrangianCallback` is refused: the model has one multiplier.
        - An ``EvalCallback`` whose ``eval_env`` is a ``DummyVecEnv`` of plain envs is re-built with each env
          wrapped for LazyAct (``Monitor`` inside ``LazyActWrapper``, the model's ``max_skip`` and ``gamma``), as
          LazyPPO wraps its own env; any other eval env must be a LazyAct VecEnv.

        :param callbacks: The callbacks given to ``learn``
        :return: The callbacks to run after the multiplier
        """
        kept = [callback for callback in callbacks if callback is not self.lagrangian_callback]
        for callback in walk_callbacks(kept):
            if isinstance(callback, CallbackList):
                callback.callbacks = [c for c in callback.callbacks if c is not self.lagrangian_callback]
        for callback in walk_callbacks(kept):
            if isinstance(callback, LagrangianCallback):
                raise ValueError(
                    "callback includes a LagrangianCallback that is not the model's own multiplier: a LazyPPO has "
                    "one, built from its arguments or given as LazyPPO(..., lagrangian_callback=...)"
                )
            elif isinstance(callback, EvalCallback):
                callback.eval_env = self._lazy_eval_env(callback.eval_env)
        return kept

    def _lazy_eval_env(self, eval_env: VecEnv) -> VecEnv:
        if isinstance(eval_env, DummyVecEnv) and not any(eval_env.env_is_wrapped(LazyActWrapper)):
            wrapped = [
                LazyActWrapper(env if is_wrapped(env, Monitor) else Monitor(env), max_skip=self.max_skip, gamma=self.gamma)
                for env in eval_env.envs
            ]
            eval_env = DummyVecEnv([lambda env=env: env for env in wrapped])  # type: ignore[misc]
        try:
            self.check_lazy_vec_env(eval_env, self.max_skip, self.gamma)
        except ValueError as error:
            raise ValueError(f"EvalCallback's eval_env: {error}") from error
        return eval_env

    def learn(
        self: SelfLazyPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "LazyPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        use_masking: bool = True,
    ) -> SelfLazyPPO:
        """
        Train for ``total_timesteps`` primitive environment steps (see SB3's ``learn``).

        With ``reset_num_timesteps=False`` training resumes: timesteps, decisions, gradient steps, alpha and
        the multiplier's measurement window carry on.

        ``use_masking`` (as in MaskablePPO): mask the action head with the envs' ``action_masks()`` where they have
        one (an env without masks trains unmasked, where MaskablePPO would refuse it). Whatever it is set to, the
        ``LazyActWrapper`` cuts a repeat whose action the env's mask rules out.
        """
        self._use_masking = use_masking
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        action_masks: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The flat action ``[k, *a]`` for an observation (see SB3's ``predict``), with MaskablePPO's
        ``action_masks``: the inner action's masks, one row per observation (e.g.
        ``sb3_contrib.common.maskable.utils.get_action_masks(env)``); the skip length is not masked.

        :param observation: The observation(s)
        :param state: Unused (no recurrent state)
        :param episode_start: Unused
        :param deterministic: Mode instead of sampling
        :param action_masks: Masks of the inner action, or None
        :return: The flat action(s) and the state
        """
        return self.policy.predict(observation, state, episode_start, deterministic, action_masks=action_masks)

    # ------------------------------------------------------------------ loading and conversion
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfLazyPPO],
        path: str,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfLazyPPO:
        """
        Load a LazyPPO model (see SB3's ``load``). A plain env (or id) is wrapped with the saved
        ``max_skip`` and ``gamma``; a VecEnv must match them.

        :raises ValueError: for a file that is not a LazyPPO model (a plain PPO or MaskablePPO: use :meth:`from_ppo`), or an
            env whose ``max_skip``, ``gamma`` or spaces differ from the saved model's
        """
        data = read_model_data(path, device=device, custom_objects=custom_objects)
        # SB3's custom_objects only replace saved entries: a setting the file lacks is set as an attribute (kwargs)
        legacy = legacy_settings(data)
        if "policy_kwargs" in legacy:
            custom_objects = {"policy_kwargs": legacy.pop("policy_kwargs"), **(custom_objects or {})}
        kwargs = {**legacy, **kwargs}
        if "vtrace_rho_bar" in data:
            raise ValueError(f"{path} is a LazyIMPALA model: load it with sb3_lazyact.impala.LazyIMPALA.load({str(path)!r})")
        if "max_skip" not in data or "lagrangian_callback" not in data:
            raise ValueError(
                f"{path} is not a LazyPPO model (it has no max_skip; its policy is {_policy_name(data)}). To start "
                "from a plain PPO or a MaskablePPO model, convert it with LazyPPO.from_ppo(path, env=..., max_skip=..., "
                "target_skip_ratio=...)"
            )
        if env is not None:
            # Wrapped as SB3 wraps it (VecTransposeImage for channel-last images) before the spaces are compared
            env = cls._wrap_env(cls.make_lazy_env(env, data["max_skip"], data["gamma"]), verbose=0)
            for name in ("observation_space", "action_space"):
                if getattr(env, name) != data[name]:
                    raise ValueError(f"{name} mismatch: the saved model has {data[name]} but the env has {getattr(env, name)}")
        return super().load(  # type: ignore[return-value]
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )

    @classmethod
    def from_ppo(
        cls: type[SelfLazyPPO],
        ppo_model: "PPO | MaskablePPO | str",
        env: GymEnv | str | None = None,
        max_skip: int = 9,
        target_skip_ratio: float = 0.0,
        trainable: str = "all",
        initial_no_skip_prob: float | None = None,
        initial_skip_ratio: float | None = None,
        device: th.device | str = "auto",
        **kwargs: Any,
    ) -> SelfLazyPPO:
        """
        Build a LazyPPO from a pre-trained PPO or sb3-contrib MaskablePPO (unconstrained pre-training), ready for
        constrained fine-tuning. From a MaskablePPO the lazy policy acts as the MaskablePPO did under the same
        masks (``predict(obs, action_masks=...)``, and training reads the env's ``action_masks()`` as MaskablePPO
        does).

        The features extractor(s), the MLP extractor, the reward value head and the action head are copied
        (the action head gets zero weights on the ``onehot(k)`` inputs), so the lazy policy starts acting as
        the PPO did. The skip head starts with zero weights and a bias: by default the maximum-entropy ``pi_k`` whose
        skip ratio is ``target_skip_ratio`` (``P(k = 0) = 0.99`` at target 0; see
        :func:`sb3_lazyact.common.policies.default_skip_initialisation`), so the constraint holds from the start and
        fine-tuning learns at which states skipping costs reward; the cost head starts at zero.

        ``trainable="all"`` (the default) then trains everything; ``"heads"`` only ``skip_net``, ``action_net``
        (and ``log_std``), ``value_net`` and ``cost_value_net``. A policy that skips much has to act differently
        (an action held for k steps is not the action of one step), which the heads alone cannot learn: measured
        on CartPole-v1 at eps 0.8, the heads reached the target at a normalised score of 0.2, the whole network at
        1.0.

        PPO hyperparameters (gamma, gae_lambda, n_epochs, learning_rate, clip_range, ent_coef, vf_coef,
        max_grad_norm, and gSDE's use_sde and sde_sample_freq) default to the PPO's; ``kwargs`` override them and pass
        any other LazyPPO argument. A gSDE PPO (rl-zoo's Pendulum, MountainCarContinuous, PyBullet settings) converts to
        a gSDE LazyPPO with its ``log_std`` (``sde_sample_freq`` then counts decisions instead of primitive steps).
        The PPO's ``n_steps`` counts primitive steps per env and rollout, LazyPPO's counts decisions, so they are
        converted: ``n_steps = max(1, round(ppo.n_steps * (1 - target_skip_ratio)))`` decisions, which span about
        the PPO's ``n_steps`` primitive steps once the policy skips at the target, and ``batch_size`` is scaled
        by the same factor (at least 2), which keeps the PPO's number of mini-batches per epoch.

        ``skip_ent_coef`` defaults to ``LinearSchedule(0.0, -0.01, 1.0)`` here where ``target_skip_ratio > 0`` (the
        constructor's default is 0.0): a skip entropy penalty that grows from nothing to -0.01 over ``learn``, so that
        the sampled ``pi_k``, on which the constraint is enforced, concentrates on the length the deterministic policy
        deploys. Measured against 0.0 (README, "Concentrating pi_k"), it lifted MinAtar Breakout at eps 0.5 from a
        normalised score of 0.66 to 0.97 over five seeds and kept the deployed skip ratio in its band on every measured
        cell of CartPole, Acrobot, LunarLander and MinAtar; pass ``skip_ent_coef=0.0`` for the former behaviour. At
        target 0 it defaults to 0.0 (:func:`from_ppo_skip_ent_coef`): there is no constraint to align the deployed
        policy with, and unconstrained CartPole fine-tuning lost its score on 2 of 10 seeds with the penalty.

        A PPO trained on a ``VecNormalize`` that normalises observations acts on normalised observations, so
        its observation statistics are carried over: the LazyAct env is wrapped in
        ``VecNormalize(norm_obs=True, norm_reward=False)`` with a copy of the PPO's ``obs_rms`` (or, if it is
        already a ``VecNormalize``, the copy replaces its statistics). A PPO loaded from a path has no
        ``VecNormalize`` (SB3 saves it separately): pass ``env=VecNormalize.load(stats_path,
        make_lazy_vec_env(...))`` with ``norm_reward=False`` yourself.

        :param ppo_model: A PPO or MaskablePPO model, or the path of its zip
        :param env: Env id, gymnasium env or LazyAct VecEnv (required when the PPO has no env)
        :param max_skip: K
        :param target_skip_ratio: eps
        :param trainable: ``"all"`` or ``"heads"``
        :param initial_no_skip_prob: Start the skip head at ``P(k = 0) = initial_no_skip_prob`` (the rest uniform)
            instead of the default
        :param initial_skip_ratio: Start the skip head at the maximum-entropy ``pi_k`` with this skip ratio instead
            of the default (``target_skip_ratio``)
        :param device: Device
        :return: The LazyPPO model
        """
        if isinstance(ppo_model, str) or hasattr(ppo_model, "__fspath__"):
            data = read_model_data(ppo_model, device=device)
            policy_class = data.get("policy_class")
            if isinstance(policy_class, type) and issubclass(policy_class, LazyActorCriticPolicy):
                raise ValueError(f"{ppo_model} is already a LazyPPO model: load it with LazyPPO.load({str(ppo_model)!r})")
            if policy_class not in _PPO_TO_LAZY_POLICY:
                raise ValueError(
                    f"{ppo_model} is not a stable_baselines3 PPO model (its policy is {_policy_name(data)}), nor an "
                    "sb3_contrib MaskablePPO one; from_ppo converts a model with one of "
                    f"{[c.__name__ for c in _PPO_TO_LAZY_POLICY]}"
                )
            algorithm = MaskablePPO if policy_class in _MASKABLE_POLICIES else PPO
            ppo_model = algorithm.load(ppo_model, device=device)
        if not isinstance(ppo_model, (PPO, MaskablePPO)):
            raise TypeError(
                "ppo_model must be a stable_baselines3 PPO or an sb3_contrib MaskablePPO (or the path of one), got "
                f"{type(ppo_model).__name__}"
            )
        ppo_policy = ppo_model.policy
        policy_name = _PPO_TO_LAZY_POLICY.get(type(ppo_policy))
        if policy_name is None:
            raise TypeError(f"unsupported PPO policy class {type(ppo_policy).__name__}: expected one of Mlp/Cnn/MultiInput")
        if ppo_policy.squash_output:
            raise ValueError("the PPO squashes its actions (squash_output=True), which LazyPPO does not support")
        if env is None:
            env = ppo_model.get_env()
            if env is None:
                raise ValueError("the PPO model has no env: pass env= (an env id, a gymnasium env or a LazyAct VecEnv)")
            if not all(env.env_is_wrapped(LazyActWrapper)):
                raise ValueError(
                    "the PPO model's env is a VecEnv of plain envs, which cannot be re-wrapped: pass env= "
                    "(an env id, a gymnasium env or sb3_lazyact.make_lazy_vec_env(...))"
                )
        check_target_skip_ratio(target_skip_ratio, check_max_skip(max_skip))
        inherited: dict[str, Any] = {name: getattr(ppo_model, name) for name in PPO_INHERITED_ARGUMENTS}
        inherited.update(kwargs)
        inherited.setdefault("skip_ent_coef", from_ppo_skip_ent_coef(target_skip_ratio))
        policy_kwargs = dict(ppo_model.policy_kwargs)
        policy_kwargs.update(inherited.pop("policy_kwargs", None) or {})
        if initial_no_skip_prob is not None:
            policy_kwargs["initial_no_skip_prob"] = initial_no_skip_prob
        if initial_skip_ratio is not None:
            policy_kwargs["initial_skip_ratio"] = initial_skip_ratio
        policy_kwargs.setdefault("ortho_init", ppo_policy.ortho_init)
        env = cls.make_lazy_env(env, max_skip, inherited["gamma"])
        # PPO's n_steps counts primitive steps, LazyPPO's decisions: at the target a decision spans 1 / (1 - eps)
        inherited["n_steps"], inherited["batch_size"] = converted_rollout(
            ppo_model.n_steps, ppo_model.batch_size, target_skip_ratio, env.num_envs, kwargs
        )
        ppo_normalizer = ppo_model.get_vec_normalize_env()
        if ppo_normalizer is not None and ppo_normalizer.norm_obs:
            env = _carry_observation_statistics(ppo_normalizer, env)
        model = cls(
            policy_name,
            env,  # type: ignore[arg-type]
            max_skip=max_skip,
            target_skip_ratio=target_skip_ratio,
            trainable=trainable,
            policy_kwargs=policy_kwargs,
            device=device,
            **inherited,
        )
        if model.observation_space != ppo_model.observation_space:
            raise ValueError(
                f"observation_space mismatch: the PPO has {ppo_model.observation_space}, the env has {model.observation_space}"
            )
        ppo_inner = ppo_model.action_space
        if composite_action_space(ppo_inner, max_skip) != model.action_space:
            raise ValueError(
                f"action_space mismatch: the PPO acts in {ppo_inner}, the env's LazyAct space is {model.action_space}"
            )
        copy_ppo_weights(ppo_policy, model.policy)
        model._build_lazy_optimizer()
        return model


def read_model_data(
    path: "str | os.PathLike[str]", device: th.device | str = "auto", custom_objects: dict[str, Any] | None = None
) -> dict[str, Any]:
    """
    Read the ``data`` part of an SB3 model zip, with clear errors for a file that is missing or damaged.

    :param path: Path of the zip (``.zip`` may be left out, as for SB3's ``load``)
    :param device: Device to load the parameters on
    :param custom_objects: As for SB3's ``load``
    :return: The saved attributes
    :raises FileNotFoundError: if there is no such file
    :raises ValueError: naming the path, if the file is not a readable SB3 zip (truncated, cut or not a zip)
    """
    try:
        data, _, _ = load_from_zip_file(path, device=device, custom_objects=custom_objects, load_data=True)
    except FileNotFoundError:
        raise
    except (ValueError, RuntimeError, EOFError, KeyError, zipfile.BadZipFile, pickle.UnpicklingError) as error:
        raise ValueError(
            f"{path} is damaged or not an SB3 model zip ({type(error).__name__}: {error}); save the model again"
        ) from error
    if data is None:
        raise ValueError(f"{path} is damaged or not an SB3 model zip: it has no 'data' entry; save the model again")
    return data


def _policy_name(data: dict[str, Any]) -> str:
    policy_class = data.get("policy_class")
    return getattr(policy_class, "__name__", str(policy_class))


def _carry_observation_statistics(ppo_normalizer: VecNormalize, env: VecEnv) -> VecNormalize:
    # The PPO acts on normalised observations: give the lazy env the same normalisation (rewards unnormalised)
    normalizer = unwrap_vec_wrapper(env, VecNormalize)
    if not isinstance(normalizer, VecNormalize):
        normalizer = VecNormalize(
            env,
            norm_obs=True,
            norm_reward=False,
            norm_obs_keys=ppo_normalizer.norm_obs_keys,
            clip_obs=ppo_normalizer.clip_obs,
            epsilon=ppo_normalizer.epsilon,
        )
        env = normalizer
    normalizer.obs_rms = copy.deepcopy(ppo_normalizer.obs_rms)
    return env  # type: ignore[return-value]


def copy_ppo_weights(ppo_policy: ActorCriticPolicy | MaskableActorCriticPolicy, lazy_policy: LazyActorCriticPolicy) -> None:
    """
    Copy a PPO (or MaskablePPO) policy's weights into a LazyAct policy so that both act alike (see
    ``LazyPPO.from_ppo``).

    :param ppo_policy: Source policy
    :param lazy_policy: Destination policy (same architecture apart from the LazyAct heads)
    """
    source = ppo_policy.state_dict()
    shared = {
        name: tensor
        for name, tensor in source.items()
        if name.split(".")[0]
        in ("features_extractor", "pi_features_extractor", "vf_features_extractor", "mlp_extractor", "value_net")
    }
    missing, unexpected = lazy_policy.load_state_dict(shared, strict=False)
    expected_missing = ("skip_net", "action_net", "cost_value_net", "log_std")
    if unexpected or any(not name.startswith(expected_missing) for name in missing):
        raise ValueError(f"PPO and LazyAct policy architectures differ: missing {missing}, unexpected {unexpected}")
    latent_dim = ppo_policy.action_net.weight.shape[1]
    ppo_log_std = getattr(ppo_policy, "log_std", None) if isinstance(ppo_policy, ActorCriticPolicy) else None
    if lazy_policy.log_std is not None and ppo_log_std is not None and lazy_policy.log_std.shape != ppo_log_std.shape:
        raise ValueError(
            f"the PPO's log_std has shape {tuple(ppo_log_std.shape)} (use_sde={ppo_policy.use_sde}), the LazyAct "
            f"policy's {tuple(lazy_policy.log_std.shape)} (use_sde={lazy_policy.use_sde}): convert with the PPO's use_sde"
        )
    with th.no_grad():
        lazy_policy.action_net.weight.zero_()
        lazy_policy.action_net.weight[:, :latent_dim].copy_(ppo_policy.action_net.weight)
        lazy_policy.action_net.bias.copy_(ppo_policy.action_net.bias)
        if lazy_policy.log_std is not None and ppo_log_std is not None:
            lazy_policy.log_std.copy_(ppo_log_std)
        lazy_policy.cost_value_net.weight.zero_()
        lazy_policy.cost_value_net.bias.zero_()


__all__ = ["LazyPPO", "PrimitiveStepProgressBar", "copy_ppo_weights"]
