"""LazyMAPPO: parameter-shared MAPPO whose agents learn when they may skip running their network."""

import inspect
import os
import zipfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance, safe_mean

from sb3_lazyact.common.lagrangian import (
    EVALUATION_SKIP_RATIO_MEASURES,
    SKIP_RATIO_MEASURES,
    LagrangianCallback,
    PIDLagrangianCallback,
    check_target_skip_ratio,
    make_lagrangian_callback,
)
from sb3_lazyact.common.losses import LAGRANGIAN_SCALES, LossLog, lazy_ppo_loss
from sb3_lazyact.common.masks import is_action_allowed
from sb3_lazyact.common.policies import SKIP_INITIALISATION_KEYS, default_skip_initialisation
from sb3_lazyact.common.semi_mdp import (
    bootstrap_truncation,
    decision_cost,
    decisions_per_rollout,
    epochs_at_target,
    rollout_without_skipping,
)
from sb3_lazyact.common.training import (
    LazyAlgorithmMixin,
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
    check_non_negative_float,
    check_ppo_arguments,
)
from sb3_lazyact.common.wrappers import check_gamma, check_max_skip, composite_action_space, decode_inner_action
from sb3_lazyact.mappo.buffers import MAPPODecisionBuffer
from sb3_lazyact.mappo.policies import CnnPolicy, LazyMAPPOPolicy, MlpPolicy, critic_observation_space
from sb3_lazyact.mappo.supersuit_compat import is_supersuit_vec_env
from sb3_lazyact.mappo.vec_env import BaseParallelEnvPool, check_env_fn, make_env_pool

SelfLazyMAPPO = TypeVar("SelfLazyMAPPO", bound="LazyMAPPO")

# Arguments a fine-tuned model takes over from the MAPPO it starts from (from_mappo), unless overridden
INHERITED_ARGUMENTS = (
    "n_envs",
    "num_workers",
    "learning_rate",
    "n_steps",
    "batch_size",
    "n_epochs",
    "gamma",
    "gae_lambda",
    "clip_range",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "normalize_value",
    "normalize_advantage",
    "use_agent_id",
    "seed",
)

# LazyMAPPO's default rollout in primitive steps per agent of each env copy: n_steps defaults to it converted to
# decisions at the target (decisions_per_rollout), as LazyPPO's default n_steps is SB3 PPO's
MAPPO_N_STEPS = 128
# ... and its epochs per rollout: n_epochs defaults to them converted at the target (epochs_at_target), which keeps
# the gradient steps per primitive step of a rollout of 1 - eps as many decisions
MAPPO_N_EPOCHS = 5
# ... and the last fraction of the constrained phase over which every learning rate falls to 0 (lr_decay): the last
# updates are small, so the deployed skip ratio is not the draw of one large update's swing (README, "The whole
# network annealed over the end of the phase")
MAPPO_LR_DECAY = 0.2

# What a LazyMAPPO zip restores besides the constructor arguments and the weights: the counters and statistics
RESTORED_STATE = (
    "num_timesteps",
    "_num_decisions",
    "_n_gradient_steps",
    "_n_updates",
    "value_normalizer",
    "ep_info_buffer",
    "ep_success_buffer",
    "_episode_num",
    "_current_progress_remaining",
    # alpha_measure="evaluation" or "calibrated": the evaluation budget and the last episode length measured
    "_eval_step_budget",
    "_eval_budget_timesteps",
    "_eval_episode_length",
    # pretrain_fraction: the primitive steps of unconstrained pre-training still to run (None: not fixed yet)
    "_pretrain_timesteps_left",
    # skip_lr_decay: the progress remaining where the decay of the last learn() call began (the saved learning rates)
    "_skip_lr_decay_start",
)

# pretrain_fraction=None: the fraction of the first learn() budget pre-trained without skipping at a target above 0
DEFAULT_PRETRAIN_FRACTION = 0.5

# The keys of the torch.save dict that LazyMAPPO wrote before it was an SB3 algorithm
PRE_SB3_SAVED_KEYS = ("policy_class", "init_kwargs", "policy", "optimizer", "lagrangian", "num_timesteps")

# Attributes of a saved multiplier that are settings (constructor arguments), not state: on load, arguments given
# to LazyMAPPO.load override them while alpha, the counters and the measurement window are restored
MULTIPLIER_SETTINGS = ("target_skip_ratio", "alpha_lr", "update_interval", "kp", "kd", "per_rollout", "tolerance", "measure")


def without_skip_initialisation(
    policy_kwargs: dict[str, Any] | None, target_skip_ratio: float | None = None
) -> dict[str, Any]:
    """
    Policy arguments without their skip head's initialisation, for a model whose skip head differs (another K or
    target).

    :param policy_kwargs: The policy arguments (not modified)
    :param target_skip_ratio: Add the default initialisation at this target
        (:func:`~sb3_lazyact.common.policies.default_skip_initialisation`); None: add none
    :return: The policy arguments
    """
    kept = {name: value for name, value in (policy_kwargs or {}).items() if name not in SKIP_INITIALISATION_KEYS}
    return kept if target_skip_ratio is None else default_skip_initialisation(kept, target_skip_ratio)


def check_pretrain_fraction(pretrain_fraction: Any, target_skip_ratio: float) -> float:
    """
    :param pretrain_fraction: LazyMAPPO's ``pretrain_fraction``: a float in ``[0, 1)`` or None
    :param target_skip_ratio: eps (checked)
    :return: The fraction; for None ``DEFAULT_PRETRAIN_FRACTION`` at a target above 0, else 0
    :raises ValueError: naming the value given, if it is not a float in ``[0, 1)``
    """
    if pretrain_fraction is None:
        return DEFAULT_PRETRAIN_FRACTION if target_skip_ratio > 0.0 else 0.0
    value = check_non_negative_float(
        "pretrain_fraction", pretrain_fraction, "the fraction of the first learn() budget trained without skipping"
    )
    if value >= 1.0:
        raise ValueError(
            f"pretrain_fraction must be in [0, 1) (the fraction of the first learn() budget trained without skipping; "
            f"1 would leave no constrained phase), got {pretrain_fraction!r}"
        )
    return value


def restore_multiplier_state(
    callback: LagrangianCallback,
    saved_state: dict[str, Any],
    gradient_steps: int,
    restart_alpha: float | None = None,
) -> None:
    """
    Give a freshly built multiplier the saved state (alpha, the PID terms, the counters and the measurement
    window) while keeping its own settings (target, step size, interval, gains: those the model was built with,
    which may override the saved ones).

    A plain multiplier loaded as a PID one starts its integral term at the saved alpha (and without a previous
    error); a PID one loaded as plain keeps its alpha. When the interval changes, the count of adjustments is
    rebased to ``gradient_steps // update_interval`` so that the next adjustment falls at the next multiple of the
    new interval (the old count would otherwise make the callback apply many adjustments at once, or none for a
    long time).

    :param callback: The multiplier of the loaded model
    :param saved_state: ``__getstate__()`` of the saved multiplier
    :param gradient_steps: Gradient steps of the loaded model so far
    :param restart_alpha: If given (``initial_alpha`` passed to ``load``), alpha (and a PID's integral term)
        restarts at this value
    """
    state = {name: value for name, value in saved_state.items() if name not in MULTIPLIER_SETTINGS}
    # the callback's own settings go through __setstate__ too (it fills the settings a state lacks with legacy values)
    state.update({name: getattr(callback, name) for name in MULTIPLIER_SETTINGS if hasattr(callback, name)})
    pid = isinstance(callback, PIDLagrangianCallback)
    if pid and "integral" not in state and "integral_lower" not in state:
        # a plain multiplier's alpha: its two edges' sum, or the single alpha of a file saved before the split
        if "alpha_lower" in state:
            state["integral"] = float(state["alpha_lower"] + state.get("alpha_upper", 0.0))
        else:
            state["integral"] = float(state.get("alpha", callback.alpha))
        state["previous_error"] = None
    if not pid:
        for name in ("integral", "integral_lower", "integral_upper", "previous_error", "previous_upper_error"):
            state.pop(name, None)
    interval_changed = saved_state.get("update_interval", callback.update_interval) != callback.update_interval
    callback.__setstate__(state)
    if interval_changed:
        callback.n_adjustments = gradient_steps // callback.update_interval
    if restart_alpha is not None:
        callback.alpha = float(restart_alpha)
        if pid:
            callback.integral = float(restart_alpha)


def _refuse_pre_sb3_file(path: str) -> None:
    # LazyMAPPO files from before it was an SB3 algorithm are torch.save dicts, not zips: say so
    try:
        data = th.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise ValueError(
            f"{path!r} is not a LazyMAPPO file (LazyMAPPO.save writes an SB3 model zip): it is not a zip, and "
            f"torch.load failed with {type(error).__name__}: {error}"
        ) from error
    if isinstance(data, dict) and all(key in data for key in PRE_SB3_SAVED_KEYS):
        raise ValueError(
            f"{path!r} was saved by LazyMAPPO before it became an SB3 algorithm (a torch.save dict, sb3-lazyact 0.1.0 "
            "before the SB3 zip format); its networks have another layout and it cannot be loaded now. Load it with "
            "the sb3-lazyact version that saved it and retrain, or train a new model"
        )
    kind = type(data).__name__ if not isinstance(data, dict) else f"dict with the keys {sorted(map(str, data))}"
    raise ValueError(f"{path!r} is not a LazyMAPPO file: it holds a {kind}; LazyMAPPO.save writes an SB3 model zip")


@dataclass
class PendingDecision:
    """An agent's decision whose action queue has not run out yet."""

    observation: np.ndarray
    critic_observation: dict[str, np.ndarray]
    action: np.ndarray
    env_action: Any
    mask: np.ndarray | None
    value: float
    cost_value: float
    skip_log_prob: float
    action_log_prob: float
    planned_steps: int
    episode_start: bool
    start_time: int
    deployed_skip: int = 0
    reward: float = 0.0
    steps: int = 0


class LazyMAPPO(LazyAlgorithmMixin, OnPolicyAlgorithm):
    """
    MAPPO (centralised critic, decentralised actors sharing their parameters) with LazyAct skip heads, on a
    PettingZoo ParallelEnv with homogeneous agents, as an SB3 ``OnPolicyAlgorithm``: SB3's callbacks, logger
    (TensorBoard with ``tensorboard_log``), ``progress_bar``, ``save`` / ``load`` zips and
    ``learn(reset_num_timesteps=False)`` apply.

    Each agent has its own action queue. At each primitive step only the agents whose queue is empty run the
    actor (one batched forward over all of them, across envs); a decision ``(k, a)`` fills the agent's queue
    with ``k + 1`` copies of ``a`` and the other agents repeat their queued action. Each decision is a semi-MDP
    transition of its agent: reward ``sum_i gamma^i r_i`` over its n primitive steps, discount ``gamma^n`` and
    cost ``1 - (1 - eps) * n`` (the ratio cost of :class:`sb3_lazyact.LazyPPO`). Where the env gives action
    masks (``observation["action_mask"]`` or ``info["action_mask"]``, ``Discrete`` action spaces) and a queued
    action becomes unavailable, the queue is cleared and the agent decides afresh (an inference like any other);
    masked actions get zero probability in the action head. The Lagrange multiplier
    alpha follows LazyPPO's rule (:class:`sb3_lazyact.LagrangianCallback`, the same defaults): a PI controller
    (``alpha_kp``, integral gain ``alpha_lr``) adjusted once per ``alpha_update_interval`` gradient steps in steps
    scaled per rollout, holding the skip ratio in the band ``[eps, eps + skip_ratio_tolerance]``. Unlike LazyPPO's,
    the ratio it acts on is calibrated by whole episodes played by the deployed (deterministic) policy
    (``alpha_measure="calibrated"``): the deployed skip lengths at the training decision states (LazyPPO's
    ``"deployed"``, thousands of decisions per rollout) plus the running mean of the offset between the skip ratio
    of evaluation episodes (on a budget of 10 % of the steps trained) and that measure. Measured at the training
    decision states alone, the deterministic policy of a fine-tuned MAPPO on simple_spread skipped 0.303 of its
    own states for a target of 0.4 while the multiplier saw it above the band, because the sampled and the
    deterministic agents reach different states; measured by the evaluation episodes alone (``"evaluation"``, about
    3 per adjustment), the ratio swung between 0.11 and 0.37 around a target of 0.2, alpha never settled and the
    return from scratch fell 18 % below MAPPO's; alpha weighs the cost in standard deviations of the
    reward advantage (``lagrangian_scale="reward"``). The skip head starts as LazyPPO's does
    (:func:`sb3_lazyact.common.policies.default_skip_initialisation`: the maximum-entropy ``pi_k`` at the target)
    and learns at a constant rate, as LazyPPO's does (``skip_lr_decay`` anneals it instead; measured, not the default).
    ``max_skip=0`` is plain MAPPO with the same code.

    Pre-training: training is the paper's two phases, unconstrained pre-training then constrained fine-tuning, in one
    model. The first ``pretrain_fraction`` of the first ``learn()`` call's budget (half of it by default, at a target
    above 0) is MAPPO with the same code: every decision takes ``k = 0``, the skip factor gets no gradient (its head
    keeps its start, the maximum-entropy ``pi_k`` at the target), alpha is held and measures nothing, the decisions
    cost what a MAPPO's do (those of target 0, which the cost critic learns as a MAPPO's does), and the rollouts and
    epochs are those of the MAPPO the lazy settings convert from
    (:func:`sb3_lazyact.common.semi_mdp.rollout_without_skipping`: ``n_steps / (1 - eps)`` decisions and ``n_epochs *
    (1 - eps)`` epochs, 100 and 5 for 60 and 8 at eps 0.4). It is the MAPPO of the same seed and settings: the
    networks start as those that ``LazyMAPPO(max_skip=0, seed=seed)`` draws (converted as :meth:`from_mappo` converts
    a MAPPO's), and the policy acts and is trained as the policy without skipping that has its weights
    (:meth:`~sb3_lazyact.common.distributions.SkipActionDistribution.without_skipping`: k from that policy's
    one-category skip factor, the action from the latent and ``k = 0`` weights in that policy's shapes), so the random
    numbers and the floats are the MAPPO's: at the switch the weights are that MAPPO's to the last bit (tested), and a
    run from scratch and a MAPPO of the same seed differ by the constrained phase alone. At its end the model is
    turned into what :meth:`from_mappo` makes of a MAPPO: the action head's ``k = 0`` column is copied to every k and
    the optimiser's state starts afresh; then the constrained phase starts (the multiplier's counters at that point,
    see :meth:`sb3_lazyact.LagrangianCallback.start_at`). Measured on simple_spread at eps 0.4 and an equal primitive
    budget, against MAPPO of the same seeds: N=3 over eleven seeds, from scratch with this pre-training -0.7 %
    (standard error 1.1 %, the per-seed differences' standard deviation 2.0 returns; before the pairing 6.6), a MAPPO
    fine-tuned by :meth:`from_mappo` +0.9 % (1.3 %), skipping from the first step (``pretrain_fraction=0``) -4.4 %
    (2.5 %); N=5 over fourteen seeds from scratch -0.7 % (1.4 %) and fine-tuned -0.6 % (1.5 %), skipping from the
    first step +0.6 % (3.8 %, four seeds) (``benchmarks/results/mappo_spread{3,5}_eps04_paired_pooled.md``,
    ``mappo_spread5_eps04_finetuned_pooled.md``). The count is in primitive steps and is saved
    with the model, so ``learn(reset_num_timesteps=False)`` and a loaded model go on where it stopped; a later
    ``learn()`` does not pre-train again. Training in chunks (``learn(chunk, reset_num_timesteps=False)`` in a loop)
    pre-trains a fraction of the first chunk only (and, with ``skip_lr_decay``, restarts the decay of the skip head's
    learning rate in every chunk): train in one call with SB3 callbacks for checkpoints and curves, or
    pre-train a MAPPO (``max_skip=0``) yourself and fine-tune it with :meth:`from_mappo`.

    Environments: ``env_fn`` is called ``n_envs`` times; the copies are stepped in this process
    (:class:`sb3_lazyact.mappo.vec_env.ParallelEnvPool`) or, with ``num_workers``, in worker processes
    (:class:`sb3_lazyact.mappo.vec_env.SubprocParallelEnvPool`). SuperSuit's preprocessing wrappers on the
    ParallelEnv are welcome (``black_death_v3`` is corrected, see :mod:`sb3_lazyact.mappo.supersuit_compat`);
    SuperSuit's vectorised env (``concat_vec_envs_v1`` of ``pettingzoo_env_to_vec_env_v1``, in-process) may be
    given as ``env_fn`` and is taken apart into its ParallelEnv copies, because its ``MarkovVectorEnv`` makes every
    agent act at every step and loses truncation. Truncation is bootstrapped with ``gamma^n V(s_end)``; an agent
    that terminates (dies) mid-episode makes no decision after its last one (which ends with ``done``), so it is
    masked out of every loss, and its slot of the fallback global state is zero; an env is reset when all its
    agents are done. Agents that *appear* mid-episode are not supported (a ``RuntimeError`` says so).

    Centralised critic observation, per agent (a ``Dict``, see
    :func:`sb3_lazyact.mappo.policies.critic_observation_space`): the agent's observation, the global state,
    the skipping fraction and, with ``use_agent_id``, the agent's one-hot id. The global state is ``env.state()``
    where the env has one, else all agents' observations stacked in ``possible_agents`` order (images along the
    channel axis; zeros for dead agents). Images reach the networks channel-first (see
    :func:`sb3_lazyact.mappo.vec_env.network_layout`). The skipping fraction is the fraction of the
    env's possible agents whose action queue is non-empty at the primitive step at which the row is evaluated,
    counted before this step's deciders choose (a queue that ran out, was cut by a mask or ended with its agent's
    episode does not count); the same definition serves the rows of decisions, of truncation bootstraps and of
    the rollout's end. Value normalisation (``normalize_value``, MAPPO's ValueNorm) keeps a running mean / std of
    the reward returns and trains V on normalised targets.

    Units (as in :class:`sb3_lazyact.LazyPPO`): ``total_timesteps`` and ``num_timesteps`` count primitive steps of
    the vectorised env (one step of each env copy counts 1, whatever its number of agents); ``n_steps`` counts
    decisions: a rollout runs primitive steps until ``n_steps`` decisions per agent of each env copy
    (``n_steps * n_envs * n_agents`` actor rows) have been made. ``num_decisions`` counts agent decisions (actor
    inference rows). Callbacks' ``_on_step`` runs once per primitive step of the vectorised env. Decisions still
    pending at the end of a rollout are not cut: their queues carry over into the next rollout, as in deployment,
    and each is recorded (with the log-probabilities and values of the policy that made it) in the rollout in which
    it finishes. A rollout's GAE bootstraps each live agent's stream with the value of the start state of its next
    decision: the stored V and C of the decision in flight if there is one, else V and C of the state the agent
    stands in. ``rollout/ep_rew_mean`` is the episode reward summed over the agents.

    :param policy: ``"MlpPolicy"``, ``"CnnPolicy"`` or a :class:`sb3_lazyact.mappo.policies.LazyMAPPOPolicy` subclass
    :param env_fn: Returns a new PettingZoo ParallelEnv (or: a SuperSuit vectorised env, see above)
    :param n_envs: Number of env copies
    :param num_workers: Worker processes stepping the copies (0: in this process)
    :param max_skip: K, the largest skip length
    :param target_skip_ratio: eps, in ``[0, K / (K + 1))``; 0 keeps alpha at 0
    :param pretrain_fraction: Fraction of the first ``learn()`` call's ``total_timesteps`` trained as MAPPO, without
        skipping, before the constrained phase (see "Pre-training" above), in ``[0, 1)``. None (default):
        ``DEFAULT_PRETRAIN_FRACTION`` (0.5) at a target above 0, 0 at target 0 (nothing to constrain);
        :meth:`from_mappo` sets 0 (its MAPPO is the pre-training). 0 constrains from the first step
    :param cost_type: ``"ratio"``: cost ``1 - (1 - eps) * n`` per decision; ``"constant"``: 1 per decision
        (the LazyAct authors' form)
    :param cost_horizon: ``"myopic"`` (cost advantage ``c_t - C(s_t)``) or ``"discounted"``
    :param alpha_lr: Step size (integral gain) of the multiplier, per rollout at unit error with ``alpha_per_rollout``
    :param alpha_update_interval: Gradient steps between two multiplier adjustments; with ``alpha_per_rollout``, a
        rollout of fewer gradient steps is adjusted once
    :param initial_alpha: Starting alpha
    :param alpha_kp: Proportional gain; ``alpha_kp`` or ``alpha_kd`` > 0 makes the multiplier a PID Lagrangian
        (:class:`sb3_lazyact.common.lagrangian.PIDLagrangianCallback`, integral gain ``alpha_lr``)
    :param alpha_kd: Derivative gain of the PID Lagrangian
    :param alpha_per_rollout: Scale each adjustment so that alpha moves ``alpha_lr * (eps - SR)`` per rollout
        whatever the number of gradient steps per rollout (see :class:`sb3_lazyact.LagrangianCallback`)
    :param skip_ratio_tolerance: Width of the band above the target (None: the one-sided constraint of the paper)
    :param alpha_measure: ``"calibrated"`` (``"deployed"`` plus the running offset to ``"evaluation"``, see
        :class:`sb3_lazyact.LagrangianCallback`), ``"evaluation"`` (the skip ratio of whole episodes the deployed
        policy plays in a copy of ``env_fn()`` before each adjustment, as :func:`sb3_lazyact.mappo.evaluate_lazy_mappo`
        plays them, in the states it reaches itself), ``"deployed"`` (that of the ``deterministic_skip`` rule at the
        training decision states, LazyPPO's default) or ``"sampled"`` (that of the skip lengths drawn). None
        (default): ``"calibrated"``, or ``"deployed"`` where ``env_fn`` is a SuperSuit vectorised env (an instance,
        of which no new copy can be made)
    :param alpha_eval_episodes: Episodes played before each adjustment with ``alpha_measure="evaluation"`` or
        ``"calibrated"``; None (default) plays them on a budget of ``EVAL_STEP_FRACTION`` (10 %,
        :mod:`sb3_lazyact.common.training`) of the primitive steps trained, whatever the episode length: the
        budget accumulates over rollouts, and the first check after a
        ``train()`` plays as many whole episodes as it holds (their length estimated by the previous evaluation; 1
        episode the first time), so alpha is adjusted once per rollout on short episodes (3.2 of simple_spread's
        25-step episodes per rollout of 8 x 100 steps, on average) and once per several rollouts on long ones.
        Episodes are seeded from ``seed`` and ``num_timesteps`` (a resumed run plays the same ones)
    :param lagrangian_scale: Units of alpha: ``"reward"``, ``"both"`` or ``"none"`` (see :class:`sb3_lazyact.LazyPPO`)
    :param learning_rate: Adam learning rate (a float or an SB3 schedule of the remaining progress)
    :param skip_lr_scale: The skip head learns with ``skip_lr_scale`` times the learning rate (as in LazyPPO)
    :param skip_lr_decay: Anneal the skip head's learning rate over the last fraction ``f`` of the constrained part
        of each ``learn()`` call (the constrained phase starts at the end of the pre-training, or at the call's
        start): constant over its first ``1 - f``, then falling linearly to 0 at the call's end, in SB3's progress
        (see :attr:`~sb3_lazyact.common.training.LazyAlgorithmMixin.skip_lr_factor`); constant in the pre-training
        and at target 0. ``False`` (default) is ``f = 0``, a constant rate; ``True`` is ``f = 1``, a linear decay over
        the whole phase; a float in ``[0, 1]`` gives ``f``. At a
        constant rate the deployed skip ratio moves by up to 0.06 in one rollout's update, also while the multiplier
        holds the band, so the policy the last update leaves is a draw from that swing (N=5 simple_spread, eps 0.4:
        between 0.35 and 0.46 over the last 60k steps of one seed). Annealed, the last updates are small: fine-tuned
        N=5 at eps 0.4 over fourteen seeds with ``True`` deployed 0.411-0.466, against 0.365-0.498 at a constant rate, but its
        return fell from 0.6 % to 2.1 % under MAPPO's, and from scratch (seeds 0-5) one seed deployed 0.364 (its
        deployed ratio drifted down over the last 40k steps, as the rest of the network learnt on, and the decayed
        skip head no longer followed the multiplier) and the return fell from 1.8 % to 3.1 % under
        (``benchmarks/results/mappo_spread5_eps04_finetuned_lrdecay_pooled.md``,
        ``mappo_spread5_eps04_scratch_lrdecay_seeds0to5_pooled.md``). Over the last fifth only (``0.2``) the same
        fine-tuned seeds deployed 0.396-0.460 at -0.5 % (the constant rate's return;
        ``mappo_spread5_eps04_finetuned_lrdecay02_pooled.md``) and from scratch 0.393-0.456 at +0.4 %, but on N=3 at
        eps 0.4 from scratch six of seven seeds deployed less than at a constant rate (by 0.019 on average) and one
        fell under the band at 0.369 (``mappo_spread3_eps04_lrdecay02_seeds4to10_pooled.md``); so either is an option,
        not the default. The total step of the skip head over the phase shrinks by ``f / 2`` of it (halves with
        ``True``): a phase too short to reach the target at a constant rate ends further from it. A resumed
        ``learn()`` starts the decay afresh from the full rate
    :param lr_decay: Anneal the learning rate of every parameter (on top of the ``learning_rate`` schedule) over the
        last fraction ``f`` of the constrained part of each ``learn()`` call, as ``skip_lr_decay`` anneals the skip
        head's alone (see :attr:`~sb3_lazyact.common.training.LazyAlgorithmMixin.lr_factor`; the two factors
        multiply): the whole network's last updates are small, so the deployed skip ratio does not drift while the
        multiplier can no longer move it. Default ``MAPPO_LR_DECAY`` (``0.2``, the last fifth); ``False`` is
        ``f = 0`` (constant rates, as before this default); ``True`` is ``f = 1``. Measured on simple_spread (README,
        "The whole network annealed over the end of the phase"): every deployed ratio in band at eps 0.4 on N=5
        (14 seeds) and N=3 (11 seeds) and at eps 0.2 on every seed measured, fine-tuned and from scratch, where
        constant rates missed one row (N=5 fine-tuned seed 13 at eps 0.4: 0.365, here 0.412); at eps 0.4 the return
        against MAPPO's is -0.5 % / +0.5 % (N=5 fine-tuned / from scratch) and -0.7 % / -1.9 % (N=3), against
        constant rates' -0.6 % / -0.7 % and +0.9 % / -0.7 %. Like an SB3 schedule it follows each call's progress:
        ``learn()`` in chunks anneals over the end of every chunk, so pass ``False`` there. At target 0 (a MAPPO) the
        rates stay constant
    :param n_steps: Decisions per agent of each env copy per rollout; default ``MAPPO_N_STEPS`` (128) primitive steps
        converted to decisions at the target, ``max(1, round(128 * (1 - eps)))`` (see
        :func:`sb3_lazyact.common.semi_mdp.decisions_per_rollout`, the rule of LazyPPO's default), so that a rollout
        spans about 128 primitive steps once the policy skips at the target. A rollout length in primitive steps (a
        MAPPO's) converts the same way: ``decisions_per_rollout(primitive_steps, eps)``
    :param batch_size: Decisions per mini-batch
    :param n_epochs: Epochs per rollout; default ``MAPPO_N_EPOCHS`` (5) converted at the target,
        ``max(1, round(5 / (1 - eps)))`` (8 at eps 0.4; see :func:`sb3_lazyact.common.semi_mdp.epochs_at_target`, the
        rule of :meth:`from_mappo`): a rollout of 1 - eps as many decisions holds 1 - eps as many mini-batches of
        ``batch_size``, so this keeps the gradient steps per primitive step of the MAPPO with the same settings
    :param gamma: Discount per primitive step
    :param gae_lambda: GAE lambda (over decisions)
    :param clip_range: PPO clipping
    :param ent_coef: Entropy coefficient of the action factor
    :param skip_ent_coef: Entropy coefficient of the skip factor: a float (< 0 penalises the entropy of ``pi_k``)
        or a schedule of the progress remaining, as in :class:`sb3_lazyact.LazyPPO`
    :param vf_coef: Reward value loss coefficient
    :param cost_vf_coef: Cost value loss coefficient
    :param max_grad_norm: Gradient clipping
    :param normalize_value: Value normalisation of the reward critic
    :param normalize_advantage: Normalise advantages per mini-batch
    :param use_agent_id: Give the critic the agent's one-hot id
    :param trainable: ``"all"`` trains every parameter; ``"heads"`` (for fine-tuning, see :meth:`from_mappo`) only
        the last layers: ``skip_net``, ``action_net`` (and ``log_std``), ``value_net`` and ``cost_value_net``
    :param stats_window_size: Episodes averaged in ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean``
    :param tensorboard_log: TensorBoard log folder (None: no TensorBoard)
    :param policy_kwargs: Arguments of the policy, as in SB3 (``net_arch``, ``activation_fn``,
        ``features_extractor_class``, ``critic_features_extractor_class``, ``initial_no_skip_prob``, ...)
    :param verbose: 1 logs to stdout
    :param seed: Seed of torch, numpy and the first env resets (``seed + i`` for copy i)
    :param device: Torch device
    :param _init_setup_model: Build the networks now (SB3's convention; ``load`` builds them later)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "CnnPolicy": CnnPolicy}
    policy: LazyMAPPOPolicy  # type: ignore[assignment]
    rollout_buffer: MAPPODecisionBuffer  # type: ignore[assignment]
    env: BaseParallelEnvPool  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[LazyMAPPOPolicy],
        env_fn: Callable[[], Any],
        n_envs: int = 8,
        num_workers: int = 0,
        max_skip: int = 2,
        target_skip_ratio: float = 0.0,
        pretrain_fraction: float | None = None,
        cost_type: str = "ratio",
        cost_horizon: str = "myopic",
        alpha_lr: float = 2.0,
        alpha_update_interval: int = 100,
        initial_alpha: float = 0.0,
        alpha_kp: float = 2.0,
        alpha_kd: float = 0.0,
        alpha_per_rollout: bool = True,
        skip_ratio_tolerance: float | None = 0.05,
        alpha_measure: str | None = None,
        alpha_eval_episodes: int | None = None,
        lagrangian_scale: str = "reward",
        learning_rate: float | Schedule = 5e-4,
        skip_lr_scale: float = 1.0,
        skip_lr_decay: bool | float = False,
        lr_decay: bool | float = MAPPO_LR_DECAY,
        n_steps: int | None = None,
        batch_size: int = 256,
        n_epochs: int | None = None,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float = 0.2,
        ent_coef: float = 0.01,
        skip_ent_coef: float | Schedule = 0.0,
        vf_coef: float = 0.5,
        cost_vf_coef: float = 0.5,
        max_grad_norm: float = 10.0,
        normalize_value: bool = True,
        normalize_advantage: bool = True,
        use_agent_id: bool = False,
        trainable: str = "all",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        # Every argument is checked before an env is built
        if not is_supersuit_vec_env(env_fn):
            check_env_fn(env_fn)
        self.max_skip = check_max_skip(max_skip)
        check_gamma(gamma)
        check_int_at_least("n_envs", n_envs, 1, "env copies")
        check_int_at_least("num_workers", num_workers, 0, "worker processes; 0 steps the env copies in this process")
        target_skip_ratio = check_target_skip_ratio(target_skip_ratio, self.max_skip)
        self.pretrain_fraction = check_pretrain_fraction(pretrain_fraction, target_skip_ratio)
        if n_steps is None:
            n_steps = decisions_per_rollout(MAPPO_N_STEPS, target_skip_ratio)
        if n_epochs is None:
            n_epochs = epochs_at_target(MAPPO_N_EPOCHS, target_skip_ratio)
        check_int_at_least("n_steps", n_steps, 1, "decisions per agent of each env copy per rollout")
        check_int_at_least("batch_size", batch_size, 2, "decisions per mini-batch")
        check_ppo_arguments(
            learning_rate if not callable(learning_rate) else learning_rate(1.0),
            n_epochs,
            gae_lambda,
            clip_range,
            ent_coef,
            skip_ent_coef,
            vf_coef,
            cost_vf_coef,
            max_grad_norm,
        )
        if alpha_eval_episodes is not None:
            check_int_at_least("alpha_eval_episodes", alpha_eval_episodes, 1, "evaluation episodes per adjustment, or None")
        if alpha_measure is None:
            alpha_measure = "deployed" if is_supersuit_vec_env(env_fn) else "calibrated"
        if alpha_measure in EVALUATION_SKIP_RATIO_MEASURES and is_supersuit_vec_env(env_fn):
            raise ValueError(
                f"alpha_measure={alpha_measure!r} plays episodes in a new copy of env_fn(), and env_fn is a SuperSuit "
                "vectorised env (an instance): pass a function that returns the ParallelEnv instead"
            )
        if isinstance(policy, str) and policy not in self.policy_aliases:
            raise ValueError(f"policy must be one of {sorted(self.policy_aliases)} or a LazyMAPPOPolicy class, got {policy!r}")
        if not isinstance(policy, str) and not (isinstance(policy, type) and issubclass(policy, LazyMAPPOPolicy)):
            raise TypeError(f"policy must be one of {sorted(self.policy_aliases)} or a LazyMAPPOPolicy class, got {policy!r}")
        self.lagrangian_callback = make_lagrangian_callback(
            target_skip_ratio,
            self.max_skip,
            alpha_lr,
            alpha_update_interval,
            initial_alpha,
            alpha_kp,
            alpha_kd,
            per_rollout=alpha_per_rollout,
            tolerance=skip_ratio_tolerance,
            measure=alpha_measure,
            allowed_measures=SKIP_RATIO_MEASURES,
        )
        self._init_evaluation_budget(alpha_eval_episodes)
        self.lagrangian_scale = check_choice("lagrangian_scale", lagrangian_scale, LAGRANGIAN_SCALES)
        policy_kwargs = default_skip_initialisation(policy_kwargs, target_skip_ratio)
        self.cost_type, self.cost_horizon, self.trainable, self.skip_lr_scale = check_lazy_settings(
            cost_type, cost_horizon, trainable, skip_lr_scale
        )
        self.skip_lr_decay = check_lr_decay("skip_lr_decay", skip_lr_decay)
        self.lr_decay = check_lr_decay("lr_decay", lr_decay)
        super().__init__(policy=policy, env=None, **on_policy_arguments(locals()))  # type: ignore[arg-type]
        self._init_lazy_settings(locals())
        # fixed by the first learn() (see pretrain_fraction); the flag is that of the rollout being trained
        self._pretrain_timesteps_left: int | None = None
        self._rollout_pretraining = False
        self.env_fn = env_fn
        self.n_envs = n_envs
        self.num_workers = num_workers
        self.normalize_value = normalize_value
        self.use_agent_id = use_agent_id
        self.value_normalizer = RunningMeanStd(shape=())
        self.env = make_env_pool(env_fn, n_envs, num_workers)
        raw_action_space = self.env.action_space
        if not isinstance(raw_action_space, (spaces.Discrete, spaces.MultiDiscrete, spaces.Box)):
            self.env.close()
            raise ValueError(f"LazyMAPPO supports Discrete, MultiDiscrete and Box action spaces, got {raw_action_space}")
        self.observation_space = self.env.actor_space
        self.action_space = composite_action_space(raw_action_space, self.max_skip)
        self.env_signature = self._space_signature()
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ model
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if self.max_skip > 0 and self.pretrain_fraction > 0.0:
            # The pre-training is the MAPPO of the same seed: the networks start as that MAPPO's (its policy drawn
            # first, from the same random state, and converted as from_mappo converts one) and the random numbers
            # go on as after the MAPPO's setup, so the pre-training trains that MAPPO (see pretrain_fraction)
            mappo_policy = self._make_policy(
                composite_action_space(self.env.action_space, 0), without_skip_initialisation(self.policy_kwargs, 0.0)
            )
            random_state = th.get_rng_state()
            self.policy = self._make_policy(self.action_space, self.policy_kwargs)
            self.policy.load_mappo_weights(mappo_policy)
            th.set_rng_state(random_state)
        else:
            self.policy = self._make_policy(self.action_space, self.policy_kwargs)
        self.policy = self.policy.to(self.device)
        self.policy.set_training_mode(False)
        self._build_lazy_optimizer()
        self.rollout_buffer = MAPPODecisionBuffer(self.gamma, self.gae_lambda, self.device)
        # A model that is not trained through learn() (a direct collect_rollouts / train) logs nowhere
        if getattr(self, "_logger", None) is None:
            self._logger = configure(None, [])
        if self.ep_info_buffer is None:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        self._clear_env_state()

    def _make_policy(self, action_space: spaces.Space, policy_kwargs: dict[str, Any]) -> LazyMAPPOPolicy:
        critic_space = critic_observation_space(
            self.env.actor_space, self.env.state_space, self.env.n_agents, self.use_agent_id
        )
        policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, action_space, self.lr_schedule, critic_observation_space=critic_space, **policy_kwargs
        )
        if not isinstance(policy, LazyMAPPOPolicy):
            raise TypeError(f"policy must be a LazyMAPPOPolicy, got {type(policy).__name__}")
        return policy

    def _clear_env_state(self) -> None:
        # Per-copy state of the envs (not saved: a loaded model resets its envs at its next rollout)
        self._pending: list[dict[str, PendingDecision]] = [{} for _ in range(self.n_envs)]
        self._episode_start: list[dict[str, bool]] = [{} for _ in range(self.n_envs)]
        self._env_time = np.zeros(self.n_envs, dtype=np.int64)
        self._episode_returns = np.zeros(self.n_envs, dtype=np.float64)
        self._episode_lengths = np.zeros(self.n_envs, dtype=np.int64)
        self._needs_reset = True

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "env_fn",
            "_pending",
            "_episode_start",
            "_env_time",
            "_episode_returns",
            "_episode_lengths",
            "_needs_reset",
            "_rollout_pretraining",
            "_last_obs",
            "_last_episode_starts",
            "_last_original_obs",
        ]

    def set_random_seed(self, seed: int | None = None) -> None:
        """
        Seed python, numpy and torch, the action space, and the env copies' next reset (``seed + i`` for copy i),
        as SB3's ``set_random_seed``.

        :param seed: The seed (None: leave the generators as they are)
        """
        if seed is not None:
            self.seed = seed
        super().set_random_seed(seed)

    def _space_signature(self) -> dict[str, Any]:
        # What a saved model must find again in the env it is loaded with
        return {
            "obs_dim": self.env.obs_dim,
            "state_dim": self.env.state_dim,
            "n_agents": self.env.n_agents,
            "action_space": repr(self.env.action_space),
        }

    @classmethod
    def from_mappo(
        cls: type[SelfLazyMAPPO],
        mappo_model: "LazyMAPPO | str",
        env_fn: Callable[[], Any],
        max_skip: int = 2,
        target_skip_ratio: float = 0.0,
        trainable: str = "all",
        initial_no_skip_prob: float | None = None,
        initial_skip_ratio: float | None = None,
        **kwargs: Any,
    ) -> SelfLazyMAPPO:
        """
        Build a LazyMAPPO from a MAPPO pre-trained without skipping (a LazyMAPPO with ``max_skip=0``, or the path it
        was saved to), ready for constrained fine-tuning.

        The actor's and the critic's features extractors and MLPs, the reward and cost value heads, the value
        normaliser and the action head (its weight on ``onehot(k)`` copied from the pre-trained ``k = 0`` column to
        every k, so the action does not depend on k at first) are copied, so the new model acts as the MAPPO did.
        The skip head starts with zero weights and a bias: by default, as in ``LazyPPO.from_ppo``, the maximum-entropy
        ``pi_k`` whose skip ratio is ``target_skip_ratio`` (see
        :func:`sb3_lazyact.common.policies.default_skip_initialisation`). The optimiser and the counters start
        afresh; ``num_timesteps`` counts the fine-tuning steps. The model does not pre-train again
        (``pretrain_fraction=0``): the MAPPO was its pre-training.

        Hyperparameters (``n_envs``, learning rate, rollout and PPO settings, ``normalize_value``, ``use_agent_id``,
        ``seed``, ``policy_kwargs``, the policy class) default to the MAPPO's; ``kwargs`` override them and pass any
        other argument. The MAPPO's ``n_steps`` counts primitive steps (one decision per agent-step), the new
        model's decisions, so it is converted at the target as :meth:`LazyPPO.from_ppo <sb3_lazyact.LazyPPO.from_ppo>`
        converts a PPO's: ``n_steps = max(1, round(mappo.n_steps * (1 - eps)))`` (see
        :func:`sb3_lazyact.common.semi_mdp.decisions_per_rollout`). ``batch_size`` counts decisions in both and is
        kept, so a rollout holds ``1 - eps`` as many mini-batches, and ``n_epochs`` is scaled by ``1 / (1 - eps)``
        to keep the MAPPO's gradient steps per primitive step: ``max(1, round(mappo.n_epochs / (1 - eps)))`` (see
        :func:`sb3_lazyact.common.semi_mdp.epochs_at_target`; 8 for the MAPPO's 5 at eps 0.4). LazyPPO keeps the
        count the other way, scaling a PPO's mini-batch by ``1 - eps``; on simple_spread at eps 0.4 (N=3, fine-tuned
        200k from the MAPPO at 200k, seeds 0 and 1, 300 deterministic episodes) the kept 800 and 5 epochs returned
        -55.4 / -55.5, a mini-batch of 480 -59.2 / -58.7, and 8 epochs of 800 -55.2 / -52.8.

        :param mappo_model: The pre-trained model (``max_skip=0``) or its path
        :param env_fn: Returns a new ParallelEnv (the kind the MAPPO was trained on)
        :param max_skip: K of the new model
        :param target_skip_ratio: eps
        :param trainable: ``"all"`` or ``"heads"`` (see the class docstring)
        :param initial_no_skip_prob: Start the skip head at ``P(k = 0) = initial_no_skip_prob`` (the rest uniform)
            instead of the default
        :param initial_skip_ratio: Start the skip head at the maximum-entropy ``pi_k`` with this skip ratio instead
            of the default (``target_skip_ratio``)
        :return: The model
        """
        if isinstance(mappo_model, str) or hasattr(mappo_model, "__fspath__"):
            mappo_model = LazyMAPPO.load(os.fspath(mappo_model), env_fn)  # type: ignore[arg-type]
        if not isinstance(mappo_model, LazyMAPPO):
            raise TypeError(f"mappo_model must be a LazyMAPPO (or the path of one), got {type(mappo_model).__name__}")
        if mappo_model.max_skip != 0:
            raise ValueError(
                f"mappo_model must be a MAPPO pre-trained without skipping (max_skip=0), got max_skip={mappo_model.max_skip}"
            )
        arguments = {name: getattr(mappo_model, name) for name in INHERITED_ARGUMENTS}
        # The MAPPO makes one decision per agent-step, so its n_steps counts primitive steps: at the target a decision
        # spans 1 / (1 - eps) of them (as from_ppo converts a PPO's)
        target_skip_ratio = check_target_skip_ratio(target_skip_ratio, check_max_skip(max_skip))
        arguments["n_steps"] = decisions_per_rollout(mappo_model.n_steps, target_skip_ratio)
        # ... and a rollout of 1 - eps as many decisions holds 1 - eps as many mini-batches of the kept batch_size, so
        # the epochs scale by 1 / (1 - eps) to keep the MAPPO's gradient steps per primitive step
        arguments["n_epochs"] = epochs_at_target(mappo_model.n_epochs, target_skip_ratio)
        # the MAPPO is the pre-training
        arguments["pretrain_fraction"] = 0.0
        # the MAPPO's own skip initialisation (that of k = 0 only) does not carry over
        policy_kwargs = without_skip_initialisation(mappo_model.policy_kwargs)
        policy_kwargs.update(kwargs.pop("policy_kwargs", None) or {})
        if initial_no_skip_prob is not None:
            policy_kwargs["initial_no_skip_prob"] = initial_no_skip_prob
        if initial_skip_ratio is not None:
            policy_kwargs["initial_skip_ratio"] = initial_skip_ratio
        arguments.update(kwargs)
        model = cls(
            mappo_model.policy_class,  # type: ignore[arg-type]
            env_fn,
            max_skip=max_skip,
            target_skip_ratio=target_skip_ratio,
            trainable=trainable,
            policy_kwargs=policy_kwargs,
            device=mappo_model.device,
            **arguments,
        )
        pretrained_spaces, new_spaces = mappo_model.env_signature, model.env_signature
        if pretrained_spaces != new_spaces:
            model.env.close()
            raise ValueError(f"env mismatch: the MAPPO was trained with {pretrained_spaces}, env_fn gives {new_spaces}")
        model.policy.load_mappo_weights(mappo_model.policy)
        model.value_normalizer.mean = np.copy(mappo_model.value_normalizer.mean)
        model.value_normalizer.var = np.copy(mappo_model.value_normalizer.var)
        model.value_normalizer.count = mappo_model.value_normalizer.count
        return model

    # ------------------------------------------------------------------ helpers
    def _value_scale(self) -> tuple[float, float]:
        return float(self.value_normalizer.mean), float(np.sqrt(self.value_normalizer.var + 1e-5))

    def _real_values(self, normalised: th.Tensor) -> np.ndarray:
        values = normalised.cpu().numpy().astype(np.float64)
        if self.normalize_value:
            mean, std = self._value_scale()
            values = values * std + mean
        return values

    def _critic_values(self, critic_observations: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        with th.no_grad():
            tensors = {key: th.as_tensor(array, device=self.device) for key, array in critic_observations.items()}
            values, cost_values = self.policy.values(tensors)
        return self._real_values(values), cost_values.cpu().numpy().astype(np.float64)

    def _skipping_fraction(self, env_idx: int) -> float:
        """
        The critic's "fraction of agents currently skipping", the one definition used for every critic row (at a
        decision, at a truncation's bootstrap and at a rollout's end): the fraction of the env's possible agents
        whose action queue is non-empty at the primitive step at which the row is evaluated, counted before this
        step's deciders choose. A queue that the step's end empties (its decision ran its planned steps, or the
        agent's episode ended) or that a mask cuts does not count.

        ``self._pending[env_idx]`` holds exactly those queues wherever this is called: a decision leaves it when
        its queue runs out, when its agent's episode ends (truncated decisions are taken out before their
        bootstrap rows are built) or when the env's mask rules its action out, and the deciders of a step enter
        it only after their rows are built.

        :param env_idx: Which env
        :return: The fraction, in ``[0, 1]``
        """
        return len(self._pending[env_idx]) / self.env.n_agents

    def _critic_rows(self, keys: list[tuple[int, str]]) -> dict[str, np.ndarray]:
        """
        The critic observations of some agents, now.

        :param keys: ``(env index, agent)`` pairs
        :return: A batch of critic observations, one row per pair
        """
        env_indices = np.array([env_idx for env_idx, _ in keys])
        agent_indices = np.array([self.env.agent_index[agent] for _, agent in keys])
        states = {env_idx: self.env.global_state(env_idx) for env_idx in set(env_indices.tolist())}
        return self.policy.critic_observation(
            self.env.last_obs[env_indices, agent_indices],
            np.stack([states[env_idx] for env_idx in env_indices.tolist()]),
            np.array([self._skipping_fraction(env_idx) for env_idx in env_indices.tolist()]),
            agent_indices,
        )

    def _reset_envs(self, indices: list[int], seeds: list[int | None]) -> None:
        self.env.reset_many(indices, seeds)
        for env_idx in indices:
            self._pending[env_idx] = {}
            self._episode_start[env_idx] = dict.fromkeys(self.env.alive[env_idx], True)
            self._episode_returns[env_idx] = 0.0
            self._episode_lengths[env_idx] = 0

    def _start_episodes(self) -> None:
        # The pool has just reset every copy: every agent starts an episode, no decision is pending
        self._clear_env_state()
        for env_idx in range(self.n_envs):
            self._episode_start[env_idx] = dict.fromkeys(self.env.alive[env_idx], True)
        self._needs_reset = False

    def _reset_all(self) -> None:
        self.env.reset()
        self._start_episodes()

    def _queued_action_unavailable(self, env_idx: int, agent: str, pending: PendingDecision) -> bool:
        mask = self.env.last_masks[env_idx].get(agent)
        if mask is None or not isinstance(self.env.action_space, spaces.Discrete):
            return False
        return not is_action_allowed(mask, pending.env_action, self.env.action_space)

    def _finish(self, env_idx: int, agent: str, done: bool, bootstrap: tuple[float, float] | None = None) -> None:
        """Record an agent's pending decision in the buffer and clear its queue."""
        self._record(env_idx, agent, self._pending[env_idx].pop(agent), done, bootstrap)

    def _record(
        self, env_idx: int, agent: str, pending: PendingDecision, done: bool, bootstrap: tuple[float, float] | None = None
    ) -> None:
        """
        Store a finished decision.

        :param env_idx: Its env
        :param agent: Its agent
        :param pending: The decision (already out of the agent's queue)
        :param done: Whether it ended the agent's episode
        :param bootstrap: ``(V, C)`` of the state reached, added with ``gamma^n`` at a truncation (C only with
            ``cost_horizon="discounted"``)
        """
        reward = pending.reward
        # pre-training is MAPPO: its decisions cost what a MAPPO's do (those of target 0, as from_mappo's MAPPO saw)
        cost_target = 0.0 if self._rollout_pretraining else self.target_skip_ratio
        cost = decision_cost(1.0, pending.steps, self.cost_type, cost_target)
        if bootstrap is not None:
            reward, cost = bootstrap_truncation(reward, cost, self.gamma**pending.steps, *bootstrap, self.cost_horizon)
        self.rollout_buffer.add(
            observation=pending.observation,
            critic_observation=pending.critic_observation,
            action=pending.action,
            mask=pending.mask,
            value=pending.value,
            cost_value=pending.cost_value,
            skip_log_prob=pending.skip_log_prob,
            action_log_prob=pending.action_log_prob,
            reward=reward,
            cost=cost,
            primitive_steps=pending.steps,
            done=done,
            episode_start=pending.episode_start,
            env_index=env_idx,
            agent_index=self.env.agent_index[agent],
            start_time=pending.start_time,
        )
        # the multiplier measures the steps the decision ran, or those the deployed policy would have planned there
        # (with "evaluation" it measures evaluation episodes instead: _measure_deployed_episodes); nothing while
        # pre-training, where k = 0 was imposed (its decisions run one step, so none is still pending after it)
        if not self._rollout_pretraining:
            self.lagrangian_callback.record_decisions([pending.steps], [pending.deployed_skip])

    def _play_deployed_episodes(self, n_episodes: int, seed: int) -> dict[str, Any]:
        """
        Play episodes with the deployed policy (deterministic, per-agent action queues) in a new copy of ``env_fn()``,
        as :func:`sb3_lazyact.mappo.evaluate_lazy_mappo` does (the multiplier's evaluation, see
        :meth:`~sb3_lazyact.common.training.LazyAlgorithmMixin._measure_deployed_episodes`).

        :param n_episodes: Episodes to play
        :param seed: Seed of their resets
        :return: ``evaluate_lazy_mappo``'s result
        """
        from sb3_lazyact.mappo.evaluation import evaluate_lazy_mappo  # it imports this module

        return evaluate_lazy_mappo(self, self.env_fn, n_eval_episodes=n_episodes, seed=seed, count_flops=False)

    def _decide(self) -> int:
        """
        One batched actor forward over every live agent whose queue is empty, in every env.

        :return: The number of decisions made
        """
        deciders: list[tuple[int, str]] = []
        for env_idx in range(self.n_envs):
            for agent in self.env.possible_agents:
                if agent in self.env.alive[env_idx] and agent not in self._pending[env_idx]:
                    deciders.append((env_idx, agent))
        if not deciders:
            return 0
        env_indices = np.array([e for e, _ in deciders])
        agent_indices = np.array([self.env.agent_index[a] for _, a in deciders])
        observations = self.env.last_obs[env_indices, agent_indices]
        critic_observations = self._critic_rows(deciders)
        masks_list = [self.env.last_masks[e].get(a) for e, a in deciders]
        use_masks = any(m is not None for m in masks_list) and isinstance(self.env.action_space, spaces.Discrete)
        masks = None
        if use_masks:
            n_actions = int(self.env.action_space.n)  # type: ignore[attr-defined]
            masks = np.stack([m if m is not None else np.ones(n_actions, dtype=bool) for m in masks_list])
        with th.no_grad():
            obs_tensor = th.as_tensor(observations, device=self.device)
            mask_tensor = None if masks is None else th.as_tensor(masks, device=self.device)
            actions, skip_log_probs, action_log_probs, deployed_skips = self.policy.act_with_deployed_skip(
                obs_tensor, mask_tensor, skip_nothing=self._rollout_pretraining
            )
        values, cost_values = self._critic_values(critic_observations)
        actions_np = actions.cpu().numpy()
        skip_np = skip_log_probs.cpu().numpy()
        action_np = action_log_probs.cpu().numpy()
        deployed_np = deployed_skips.cpu().numpy()
        for row, (env_idx, agent) in enumerate(deciders):
            flat = actions_np[row]
            env_action = decode_inner_action(flat[1:], self.env.action_space)
            if isinstance(self.env.action_space, spaces.Box):
                env_action = np.clip(env_action, self.env.action_space.low, self.env.action_space.high)
            self._pending[env_idx][agent] = PendingDecision(
                observation=observations[row].copy(),
                critic_observation={key: array[row].copy() for key, array in critic_observations.items()},
                action=flat.copy(),
                env_action=env_action,
                mask=None if masks is None else masks[row],
                value=float(values[row]),
                cost_value=float(cost_values[row]),
                skip_log_prob=float(skip_np[row]),
                action_log_prob=float(action_np[row]),
                planned_steps=round(float(flat[0])) + 1,
                deployed_skip=int(deployed_np[row]),
                episode_start=self._episode_start[env_idx].get(agent, False),
                start_time=int(self._env_time[env_idx]),
            )
            self._episode_start[env_idx][agent] = False
        self._num_decisions += len(deciders)
        return len(deciders)

    def _cut_unavailable(self, env_idx: int) -> None:
        """End the pending decisions whose queued action the env's latest action mask rules out."""
        for agent in list(self._pending[env_idx]):
            if self._queued_action_unavailable(env_idx, agent, self._pending[env_idx][agent]):
                self._finish(env_idx, agent, done=False)

    def _step_envs(self) -> list[dict[str, Any]]:
        """
        One primitive step of every env (in parallel where the pool has workers): every live agent takes the
        first action of its queue. Afterwards, per env, the queues that ran out, the decisions of agents whose
        episode ended and those whose queued action the new mask rules out are recorded, so that
        ``self._pending`` holds the non-empty queues (see :meth:`_skipping_fraction`); an env whose agents are all
        done is reset.

        :return: Per env, its rewards, terminations and truncations (for the callbacks' ``locals``)
        """
        alive = [[a for a in self.env.possible_agents if a in self.env.alive[env_idx]] for env_idx in range(self.n_envs)]
        actions = [
            {agent: self._pending[env_idx][agent].env_action for agent in alive[env_idx]} for env_idx in range(self.n_envs)
        ]
        results = self.env.step_many(list(range(self.n_envs)), actions)
        finished_envs: list[int] = []
        for env_idx, (_, rewards, terminations, truncations, _) in enumerate(results):
            if self._process_step(env_idx, alive[env_idx], rewards, terminations, truncations):
                finished_envs.append(env_idx)
        if finished_envs:
            self._reset_envs(finished_envs, [None] * len(finished_envs))
        return [
            dict(rewards=rewards, terminations=terminations, truncations=truncations)
            for _, rewards, terminations, truncations, _ in results
        ]

    def _process_step(
        self,
        env_idx: int,
        alive: list[str],
        rewards: dict[str, Any],
        terminations: dict[str, Any],
        truncations: dict[str, Any],
    ) -> bool:
        """
        Book one primitive step of one env (see :meth:`_step_envs`).

        :return: Whether all its agents are done (the env is to be reset)
        """
        check_finite_step(
            self.env.last_obs[env_idx],
            np.array(list(rewards.values()), dtype=np.float64),
            self.num_timesteps,
            "step a copy of env_fn() by hand with the same actions",
        )
        self._env_time[env_idx] += 1
        self._episode_lengths[env_idx] += 1
        still_present = self.env.present[env_idx]
        truncated: list[str] = []
        finished: list[str] = []
        for agent in alive:
            pending = self._pending[env_idx][agent]
            reward = float(rewards.get(agent, 0.0))
            pending.reward += self.gamma**pending.steps * reward
            pending.steps += 1
            self._episode_returns[env_idx] += reward
            if terminations.get(agent, False) or (agent not in still_present and not truncations.get(agent, False)):
                self._finish(env_idx, agent, done=True)
                finished.append(agent)
            elif truncations.get(agent, False):
                truncated.append(agent)
            elif pending.steps >= pending.planned_steps:
                self._finish(env_idx, agent, done=False)
        # A truncated agent's queue ends with its episode: out of the pending ones before the bootstrap rows
        truncated_decisions = [self._pending[env_idx].pop(agent) for agent in truncated]
        self._cut_unavailable(env_idx)
        if truncated:
            # Bootstrap with V of the state the truncated agents stand in: gamma^n V(s_end)
            values, cost_values = self._critic_values(self._critic_rows([(env_idx, agent) for agent in truncated]))
            for row, (agent, pending) in enumerate(zip(truncated, truncated_decisions, strict=True)):
                bootstrap = (float(values[row]), float(cost_values[row]))
                self._record(env_idx, agent, pending, done=True, bootstrap=bootstrap)
                finished.append(agent)
        for agent in finished:
            self.env.mark_dead(env_idx, agent)
        if self.env.alive[env_idx]:
            return False
        self.ep_info_buffer.append(  # type: ignore[union-attr]
            {"r": float(self._episode_returns[env_idx]), "l": int(self._episode_lengths[env_idx])}
        )
        self._episode_num += 1
        return True

    def _flush(self) -> None:
        """
        End of rollout: give every live agent's stream the values its GAE bootstraps with, those of the start state
        of its next decision. Pending decisions are not cut: they carry over to the next rollout, where they are
        recorded when they finish. An agent with a decision in flight gets that decision's stored V and C (its next
        decision started there); an agent without one decides at the next step, in the state it stands in now, and
        gets V and C of it.
        """
        keys: list[tuple[int, str]] = []
        for env_idx in range(self.n_envs):
            for agent in self.env.possible_agents:
                if agent not in self.env.alive[env_idx]:
                    continue
                pending = self._pending[env_idx].get(agent)
                if pending is not None:
                    self.rollout_buffer.set_last_values(
                        env_idx, self.env.agent_index[agent], pending.value, pending.cost_value
                    )
                    continue
                keys.append((env_idx, agent))
        if keys:
            values, cost_values = self._critic_values(self._critic_rows(keys))
            for (env_idx, agent), value, cost_value in zip(keys, values, cost_values, strict=True):
                self.rollout_buffer.set_last_values(env_idx, self.env.agent_index[agent], float(value), float(cost_value))

    # ------------------------------------------------------------------ the SB3 loop
    def collect_rollouts(  # type: ignore[override]
        self,
        env: BaseParallelEnvPool | None = None,
        callback: BaseCallback | None = None,
        rollout_buffer: MAPPODecisionBuffer | None = None,
        n_rollout_steps: int | None = None,
    ) -> bool:
        """
        Run primitive steps in every env until ``n_rollout_steps`` decisions per agent of each env copy have been
        made, and fill the rollout buffer with the decisions that finished.

        :param env: The env pool (default: the model's)
        :param callback: Callback run at each primitive step of the vectorised env (None: none, e.g. outside ``learn``)
        :param rollout_buffer: The buffer (default: the model's)
        :param n_rollout_steps: Decisions per agent of each env copy (default: ``n_steps``); in a rollout of the
            pre-training (see ``pretrain_fraction``) converted to ``n_rollout_steps / (1 - eps)``, the steps they
            span at the target (:func:`~sb3_lazyact.common.semi_mdp.rollout_without_skipping`)
        :return: False if a callback stopped training
        """
        assert env is None or env is self.env, "LazyMAPPO collects rollouts in its own env pool"
        assert rollout_buffer is None or rollout_buffer is self.rollout_buffer, "LazyMAPPO fills its own buffer"
        n_rollout_steps = self.n_steps if n_rollout_steps is None else n_rollout_steps
        self._rollout_pretraining = bool(self._pretrain_timesteps_left)
        if self._rollout_pretraining:  # decisions at the target, converted to steps that decide every time
            n_rollout_steps = rollout_without_skipping(n_rollout_steps, self.n_epochs, self.target_skip_ratio)[0]
        if self._needs_reset:
            self._reset_all()
        self.rollout_buffer.reset()
        if not self._rollout_pretraining:
            self._measure_deployed_policy_if_due()
            self.lagrangian_callback.maybe_update(self._n_gradient_steps)
        self.logger.record("lazyact/alpha", self.alpha)
        self.logger.record("lazyact/pretraining", float(self._rollout_pretraining))
        start_timesteps = self.num_timesteps
        self.policy.set_training_mode(False)
        if callback is not None:
            callback.on_rollout_start()
        target = n_rollout_steps * self.n_envs * self.env.n_agents
        decisions = 0
        while decisions < target:
            decisions += self._decide()
            infos = self._step_envs()
            self.num_timesteps += self.n_envs
            if callback is not None:
                callback.update_locals(locals())
                if not callback.on_step():
                    return False
        self._flush()
        if self._rollout_pretraining:
            self._pretrain_timesteps_left = max(0, int(self._pretrain_timesteps_left) - (self.num_timesteps - start_timesteps))
        self.rollout_buffer.compute_returns_and_advantage(myopic_cost=self.cost_horizon == "myopic")
        if callback is not None:
            callback.update_locals(locals())
            callback.on_rollout_end()
        return True

    def train(self) -> None:
        """
        PPO epochs over the decisions of the rollout buffer (:func:`~sb3_lazyact.common.losses.lazy_ppo_loss`). A
        rollout of the pre-training (see ``pretrain_fraction``) trains as MAPPO: the epochs of
        :func:`~sb3_lazyact.common.semi_mdp.rollout_without_skipping` and no gradient to the skip factor (k = 0 was
        imposed, not chosen); the cost critic learns the costs of target 0, as a MAPPO's does. The last one ends the
        pre-training.
        """
        buffer = self.rollout_buffer
        if len(buffer) == 0:
            return
        pretraining = self._rollout_pretraining
        self._update_learning_rate(self.policy.optimizer)
        if self.normalize_value:
            self.value_normalizer.update(buffer.data["returns"].astype(np.float64))
        value_scale = self._value_scale() if self.normalize_value else None
        coefficients = self._loss_coefficients(float(self.clip_range), lagrangian_scale=self.lagrangian_scale)
        n_epochs = self.n_epochs
        if pretraining:
            coefficients = coefficients._replace(skip_ent_coef=0.0)
            n_epochs = rollout_without_skipping(self.n_steps, self.n_epochs, self.target_skip_ratio)[1]
        alpha = self.alpha
        self.policy.set_training_mode(True)
        losses = LossLog()
        for _ in range(n_epochs):
            for batch in buffer.get(self.batch_size, value_scale):
                # in the pre-training the policy without skipping: the skip factor's terms are 0, without gradient
                skip_log_prob, action_log_prob, skip_entropy, action_entropy = self.policy.evaluate_actions(
                    batch.observations, batch.actions, batch.masks, skip_nothing=pretraining
                )
                values, cost_values = self.policy.values(batch.critic_observations)
                lazy_loss = lazy_ppo_loss(
                    batch,
                    batch.old_action_log_prob,
                    skip_log_prob,
                    action_log_prob,
                    skip_entropy,
                    action_entropy,
                    values,
                    cost_values,
                    alpha,
                    coefficients,
                )
                self.policy.optimizer.zero_grad()
                lazy_loss.loss.backward()
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
                self._n_gradient_steps += 1
                losses.add(lazy_loss)
            self._n_updates += 1
        self.policy.set_training_mode(False)
        data = buffer.data
        self.logger.record("train/policy_gradient_loss", safe_mean(losses.policy_losses))
        self.logger.record("train/value_loss", safe_mean(losses.value_losses))
        self.logger.record("train/entropy_loss", safe_mean(losses.entropy_losses))
        self.logger.record("train/skip_entropy_loss", safe_mean(losses.skip_entropy_losses))
        self.logger.record("train/skip_ent_coef", coefficients.skip_ent_coef)
        self.logger.record("train/clip_fraction", safe_mean(losses.clip_fractions))
        self.logger.record("train/explained_variance", float(explained_variance(data["values"], data["returns"])))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self._record_lazyact(data["primitive_steps"], losses.cost_value_losses)
        if pretraining and self._pretrain_timesteps_left == 0:
            self._end_pretraining()

    def _end_pretraining(self) -> None:
        """
        The switch from the pre-training to the constrained phase, what :meth:`from_mappo` does to a MAPPO: the action
        head's ``k = 0`` column (the only one trained) is copied to every k, so the model acts as the pre-trained
        policy did whatever k it chooses, and the optimiser's state starts afresh (Adam's moments and step counts:
        carried over, the parameters that had zero gradients so far, the k > 0 columns, would take steps several
        times the learning rate at first); the multiplier and the evaluation budget start counting now.
        """
        with th.no_grad():
            action_net = self.policy.action_net
            latent_dim = action_net.in_features - (self.max_skip + 1)
            action_net.weight[:, latent_dim + 1 :] = action_net.weight[:, latent_dim : latent_dim + 1]
        self.policy.optimizer.state.clear()
        self.lagrangian_callback.start_at(self._n_gradient_steps)
        self._start_skip_lr_decay()
        self._eval_step_budget = 0.0
        self._eval_budget_timesteps = self.num_timesteps

    def _in_pretraining(self) -> bool:
        """:return: Whether pre-training steps are still to run (see ``pretrain_fraction``)"""
        return bool(self._pretrain_timesteps_left)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        given = callback if isinstance(callback, list) else [callback] if isinstance(callback, BaseCallback) else []
        for found in walk_callbacks(given):
            if isinstance(found, EvalCallback):
                raise TypeError(
                    "EvalCallback evaluates on a gymnasium VecEnv, which a LazyMAPPO model does not act in; evaluate "
                    "with a callback that calls sb3_lazyact.mappo.evaluate_lazy_mappo(self.model, env_fn) every N "
                    "steps (its _on_step), or with evaluate_lazy_mappo after learn"
                )
            if isinstance(found, LagrangianCallback):
                raise ValueError(
                    "callback includes a LagrangianCallback: a LazyMAPPO has its own multiplier "
                    "(model.lagrangian_callback, built from its alpha_* arguments); leave it out of callback"
                )
        return super()._init_callback(callback, progress_bar)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        if self._needs_reset:
            self._last_obs = None  # a loaded model: its copies start afresh
        # SB3 resets the pool (all copies, seeded by set_random_seed) when it restarts the count or has no observations
        resets = reset_num_timesteps or self._last_obs is None
        if self._pretrain_timesteps_left is None:  # the first learn() fixes the pre-training's length
            self._pretrain_timesteps_left = round(self.pretrain_fraction * total_timesteps)
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if resets:
            self._start_episodes()
        return result

    # ------------------------------------------------------------------ acting, saving and loading
    def predict(  # type: ignore[override]
        self, observations: dict[str, Any], deterministic: bool = True
    ) -> dict[str, tuple[int, Any]]:
        """
        One decision per agent (no queue: the caller repeats each action k more times).

        :param observations: Observation per agent, as the env gives them
        :param deterministic: Modes instead of samples
        :return: ``(k, action)`` per agent
        """
        agents = list(observations)
        obs = np.stack([self.env.actor_obs(observations[agent]) for agent in agents])
        masks_list = [self.env.action_mask(observations[agent], None) for agent in agents]
        masks = None
        if any(m is not None for m in masks_list) and isinstance(self.env.action_space, spaces.Discrete):
            n_actions = int(self.env.action_space.n)
            masks = th.as_tensor(np.stack([m if m is not None else np.ones(n_actions, dtype=bool) for m in masks_list]))
        with th.no_grad():
            actions, _, _ = self.policy.act(th.as_tensor(obs, device=self.device), masks, deterministic=deterministic)
        actions_np = actions.cpu().numpy()
        return {
            agent: (round(float(flat[0])), decode_inner_action(flat[1:], self.env.action_space))
            for agent, flat in zip(agents, actions_np, strict=True)
        }

    def evaluate_lazy(
        self, env_fn: Callable[[], Any], n_eval_episodes: int = 10, deterministic: bool = True, count_flops: bool = True
    ) -> dict[str, Any]:
        """
        Evaluate with per-agent action queues (:func:`sb3_lazyact.mappo.evaluate_lazy_mappo`); this is how
        :func:`sb3_lazyact.evaluate_lazy_policy` evaluates a LazyMAPPO model.

        :param env_fn: Returns a new PettingZoo ParallelEnv of the kind the model was trained on
        :param n_eval_episodes: Episodes to run
        :param deterministic: Modes of the skip and action distributions instead of samples
        :param count_flops: Count the FLOPs of one agent's actor forward
        :return: See :func:`sb3_lazyact.mappo.evaluate_lazy_mappo`
        :raises TypeError: if ``env_fn`` is a gymnasium env or a VecEnv (or not callable)
        """
        import gymnasium as gym
        from stable_baselines3.common.vec_env import VecEnv

        from sb3_lazyact.mappo.evaluation import evaluate_lazy_mappo  # it imports this module

        if not callable(env_fn) or isinstance(env_fn, (gym.Env, VecEnv)):
            raise TypeError(
                f"env must be a function returning a new PettingZoo ParallelEnv for a LazyMAPPO model, got {env_fn!r}"
            )
        return evaluate_lazy_mappo(
            self, env_fn, n_eval_episodes=n_eval_episodes, deterministic=deterministic, count_flops=count_flops
        )

    def get_env(self) -> BaseParallelEnvPool:  # type: ignore[override]
        """
        :return: The env pool (SB3's callbacks read ``num_envs`` from it)
        """
        return self.env

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """
        Not available: the env copies are built from ``env_fn``; build a new model (or ``load`` with another
        ``env_fn``) instead.

        :raises TypeError: always
        """
        raise TypeError(
            "LazyMAPPO builds its env copies from env_fn: set_env does not apply; use "
            "LazyMAPPO.load(path, env_fn, n_envs=...) to continue training on other copies"
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfLazyMAPPO],
        path: "str | os.PathLike[str]",
        env_fn: Callable[[], Any],
        device: th.device | str = "cpu",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        **kwargs: Any,
    ) -> SelfLazyMAPPO:
        """
        Load a model saved with :meth:`save` (an SB3 zip; its data is unpickled: load only files you trust).

        Arguments in ``kwargs`` override the saved constructor arguments. The multiplier's state (alpha, the PID
        terms, its counters and measurement window) is restored, its settings (``target_skip_ratio``, ``alpha_lr``,
        ``alpha_update_interval``, ``alpha_kp``, ``alpha_kd``) are the given ones (see
        :func:`restore_multiplier_state`); ``initial_alpha`` restarts alpha at that value; ``learning_rate`` and
        ``skip_lr_scale`` set the restored optimiser's learning rates. The counters (``num_timesteps``, decisions,
        gradient steps, updates), the value normaliser and the episode statistics are restored; the env copies
        start afresh (``learn(reset_num_timesteps=False)`` resets them at its first rollout and counts on).

        :param path: File path
        :param env_fn: Returns a new ParallelEnv (the same kind as in training)
        :param device: Torch device
        :param custom_objects: As for SB3's ``load``
        :param print_system_info: As for SB3's ``load``
        :param kwargs: Constructor arguments to override (e.g. ``n_envs``, ``num_workers``, ``target_skip_ratio``)
        :return: The model
        :raises FileNotFoundError: if there is no file at ``path``
        :raises ValueError: if the file is not a LazyMAPPO model (e.g. a LazyPPO zip, or a LazyMAPPO file from before
            the SB3 format), or the env does not match the saved model
        """
        path = os.fspath(path)
        if not os.path.exists(path) and not os.path.exists(f"{path}.zip"):
            raise FileNotFoundError(f"no LazyMAPPO file at {path!r}: give the path that LazyMAPPO.save(path) wrote")
        file = path if os.path.exists(path) else f"{path}.zip"
        if not zipfile.is_zipfile(file):
            _refuse_pre_sb3_file(file)
        with zipfile.ZipFile(file) as archive:
            if "data" not in archive.namelist():  # a torch.save file is a zip too, without SB3's entries
                _refuse_pre_sb3_file(file)
        try:
            data, params, _ = load_from_zip_file(
                file, device=device, custom_objects=custom_objects, print_system_info=print_system_info
            )
        except (ValueError, RuntimeError, EOFError, KeyError, zipfile.BadZipFile) as error:
            raise ValueError(f"{path!r} is damaged or not an SB3 model zip ({type(error).__name__}: {error})") from error
        if data is None or params is None:
            raise ValueError(f"{path!r} is damaged or not an SB3 model zip: it lacks its data or its parameters")
        policy_class = data.get("policy_class")
        if not (isinstance(policy_class, type) and issubclass(policy_class, LazyMAPPOPolicy)):
            name = getattr(policy_class, "__name__", repr(policy_class))
            raise ValueError(
                f"{path!r} is not a LazyMAPPO file: it is an SB3 model zip of another algorithm (policy {name}); load "
                "it with the class that saved it (LazyPPO.load(path) for a LazyPPO model), and LazyMAPPO models with "
                "LazyMAPPO.load"
            )
        saved_callback = data["lagrangian_callback"]
        saved_state = saved_callback.__getstate__()
        arguments = {
            name: data[name]
            for name in inspect.signature(cls.__init__).parameters
            if name in data and name not in ("policy", "env_fn", "device", "seed")
        }
        arguments.update(
            seed=data.get("seed"),
            target_skip_ratio=saved_callback.target_skip_ratio,
            alpha_lr=saved_callback.alpha_lr,
            alpha_update_interval=saved_callback.update_interval,
            alpha_kp=getattr(saved_callback, "kp", 0.0),
            alpha_kd=getattr(saved_callback, "kd", 0.0),
            alpha_per_rollout=getattr(saved_callback, "per_rollout", False),
            skip_ratio_tolerance=getattr(saved_callback, "tolerance", None),
            alpha_measure=getattr(saved_callback, "measure", "sampled"),
        )
        # saved before LazyMAPPO had LazyPPO's constraint defaults: it loads with the settings it was trained with
        arguments.update(legacy_settings(data))
        if "pretrain_fraction" not in data:  # saved before pre-training existed: trained constrained from the start
            arguments["pretrain_fraction"] = 0.0
        if "skip_lr_decay" not in data:  # saved before the decay existed: its skip head learnt at a constant rate
            arguments["skip_lr_decay"] = False
        if "lr_decay" not in data:  # saved before lr_decay existed: it learnt at the rate of its schedule
            arguments["lr_decay"] = False
        arguments.update(kwargs)
        model = cls(policy_class, env_fn, device=device, _init_setup_model=False, **arguments)  # type: ignore[arg-type]
        saved, current = data.get("env_signature"), model.env_signature
        if saved is not None and saved != current:
            model.env.close()
            differences = ", ".join(f"{key} {saved[key]} (env: {current[key]})" for key in saved if saved[key] != current[key])
            raise ValueError(f"env mismatch: the model in {path} was saved with {differences}")
        for name in RESTORED_STATE:
            if name in data:
                setattr(model, name, data[name])
        if "_pretrain_timesteps_left" not in data:
            model._pretrain_timesteps_left = 0
        model._setup_model()
        model.set_parameters(params, exact_match=True, device=device)
        # the saved optimiser state brings back the saved learning rates and scales: the model's own ones apply
        for group, lr_scale, skip_head in zip(
            model.policy.optimizer.param_groups, (1.0, model.skip_lr_scale), (False, True), strict=True
        ):
            group["lr_scale"], group["skip_head"] = lr_scale, skip_head
        model._set_learning_rates(model.policy.optimizer)
        restore_multiplier_state(
            model.lagrangian_callback,
            saved_state,
            int(model._n_gradient_steps),
            restart_alpha=kwargs.get("initial_alpha"),
        )
        return model
