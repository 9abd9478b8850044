"""What every lazy algorithm trains and logs: the arguments it hands to SB3's ``OnPolicyAlgorithm`` and keeps,
parameter groups, the multiplier's read-outs, ``lazyact/*``, and the SB3 ``learn`` entry point with its callbacks."""

from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import safe_mean
from torch import nn

from sb3_lazyact.common.lagrangian import EVALUATION_SKIP_RATIO_MEASURES, LagrangianCallback, skip_ratio
from sb3_lazyact.common.losses import LossCoefficients
from sb3_lazyact.common.validation import skip_ent_coef_value

SelfLazyAlgorithm = TypeVar("SelfLazyAlgorithm", bound="LazyAlgorithmMixin")

# The last layers that trainable="heads" fine-tunes (plus log_std for continuous actions)
HEAD_NAMES = ("skip_net", "action_net", "value_net", "cost_value_net")

# Constructor arguments that a lazy algorithm hands to SB3's OnPolicyAlgorithm.__init__ as they are (by name)
ON_POLICY_ARGUMENTS = (
    "learning_rate",
    "n_steps",
    "gamma",
    "gae_lambda",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "stats_window_size",
    "tensorboard_log",
    "policy_kwargs",
    "verbose",
    "seed",
    "device",
)

# Constructor arguments that every lazy algorithm keeps as attributes of the same name (SB3's OnPolicyAlgorithm
# does not store them; PPO stores the first four itself)
LAZY_PPO_SETTINGS = ("batch_size", "n_epochs", "clip_range", "normalize_advantage", "skip_ent_coef", "cost_vf_coef")


# alpha_measure="evaluation" or "calibrated" with alpha_eval_episodes=None: the deployed policy plays its evaluation
# episodes on a budget of this fraction of the primitive steps trained
EVAL_STEP_FRACTION = 0.1

# Settings whose default changed, with the value a model saved before they existed was trained with. Both
# changed in one release: a file with ``lagrangian_scale`` was saved after it, so a policy_kwargs without
# ``deterministic_skip`` there means the policy had the new default, not the legacy one
LEGACY_SETTINGS: dict[str, Any] = {"lagrangian_scale": "none"}
LEGACY_POLICY_SETTINGS: dict[str, Any] = {"deterministic_skip": "mode"}


def legacy_settings(data: dict[str, Any]) -> dict[str, Any]:
    """
    The settings a saved model lacks because it was saved before they existed, with the values it was trained
    with (not today's defaults), so that loading it does not silently change how it trains or acts.

    :param data: The ``data`` part of a LazyPPO or LazyMAPPO zip
    :return: The missing top-level attributes, and ``policy_kwargs`` completed (``LazyPPO.load`` gives the latter,
        an entry the file has, to SB3's ``custom_objects`` and the attributes to ``load``'s ``kwargs``; ``LazyMAPPO.load``
        passes all of them to the constructor)
    """
    settings = {name: value for name, value in LEGACY_SETTINGS.items() if name not in data}
    if "lagrangian_scale" not in data and data.get("standardize_lagrangian_terms"):
        # saved while the setting was a bool: True standardised both advantages
        settings["lagrangian_scale"] = "both"
    policy_kwargs = data.get("policy_kwargs")
    if isinstance(policy_kwargs, dict) and "lagrangian_scale" not in data:
        missing = {name: value for name, value in LEGACY_POLICY_SETTINGS.items() if name not in policy_kwargs}
        if missing:
            settings["policy_kwargs"] = {**policy_kwargs, **missing}
    return settings


def _pick(arguments: Mapping[str, Any], names: tuple[str, ...]) -> dict[str, Any]:
    missing = [name for name in names if name not in arguments]
    if missing:
        raise KeyError(f"the constructor's arguments lack {missing}; pass its locals() (it takes {list(names)})")
    return {name: arguments[name] for name in names}


def on_policy_arguments(arguments: Mapping[str, Any]) -> dict[str, Any]:
    """
    The keyword arguments of SB3's ``OnPolicyAlgorithm.__init__`` for a lazy algorithm: those of
    ``ON_POLICY_ARGUMENTS`` taken by name from the algorithm's constructor, gSDE's ``use_sde`` and
    ``sde_sample_freq`` where the constructor takes them (LazyPPO; else ``use_sde=False``, ``sde_sample_freq=-1``)
    and ``_init_setup_model=False`` (the algorithm sets its model up itself, once its own attributes exist).

    :param arguments: The constructor's arguments, with the values it checked or defaulted (its ``locals()``)
    :return: Keyword arguments for ``OnPolicyAlgorithm.__init__`` (besides ``policy`` and ``env``)
    :raises KeyError: naming the arguments missing from ``arguments``
    """
    return {
        **_pick(arguments, ON_POLICY_ARGUMENTS),
        "use_sde": bool(arguments.get("use_sde", False)),
        "sde_sample_freq": int(arguments.get("sde_sample_freq", -1)),
        "_init_setup_model": False,
    }


def trainable_parameters(policy: nn.Module, trainable: str) -> list[nn.Parameter]:
    """
    :param policy: A lazy policy (with ``skip_net``, ``action_net``, ``value_net``, ``cost_value_net`` and
        ``log_std``, None for discrete actions)
    :param trainable: ``"all"``: every parameter; ``"heads"``: those of the heads and ``log_std``
    :return: The parameters the optimiser updates
    """
    if trainable == "all":
        return list(policy.parameters())
    params = [p for name in HEAD_NAMES for p in getattr(policy, name).parameters()]
    log_std = getattr(policy, "log_std", None)
    if log_std is not None:
        params.append(log_std)
    return params


def lazy_parameter_groups(policy: nn.Module, trainable: str, skip_lr_scale: float) -> list[dict[str, Any]]:
    """
    Freeze what ``trainable`` leaves out (``requires_grad=False``) and split the rest into the optimiser's two
    parameter groups: the skip head learns at ``skip_lr_scale`` times the learning rate (its gradient carries a
    weaker signal than the action head's: the effect of a skip length shows only in later rewards). Each group
    holds its factor as ``"lr_scale"``, which :func:`set_learning_rate` applies.

    :param policy: A lazy policy (see :func:`trainable_parameters`)
    :param trainable: ``"all"`` or ``"heads"``
    :param skip_lr_scale: Factor of the skip head's learning rate
    :return: ``[{"params": other trainable parameters, "lr_scale": 1.0}, {"params": skip head, "lr_scale": skip_lr_scale}]``
    """
    trainable_params = trainable_parameters(policy, trainable)
    trainable_ids = {id(p) for p in trainable_params}
    for param in policy.parameters():
        param.requires_grad_(id(param) in trainable_ids)
    skip_ids = {id(p) for p in policy.skip_net.parameters()}
    return [
        {"params": [p for p in trainable_params if id(p) not in skip_ids], "lr_scale": 1.0, "skip_head": False},
        {"params": [p for p in trainable_params if id(p) in skip_ids], "lr_scale": skip_lr_scale, "skip_head": True},
    ]


def set_learning_rate(optimizer: th.optim.Optimizer, learning_rate: float, skip_lr_factor: float = 1.0) -> None:
    """
    Set each parameter group's learning rate to ``learning_rate`` times its ``"lr_scale"`` (1 where it has none),
    and the skip head's group (``"skip_head"``) times ``skip_lr_factor`` as well.

    :param optimizer: The optimiser (groups from :func:`lazy_parameter_groups`)
    :param learning_rate: The base learning rate
    :param skip_lr_factor: Factor of the skip head's group on top of its scale (see ``skip_lr_decay``)
    """
    for group in optimizer.param_groups:
        factor = skip_lr_factor if group.get("skip_head", False) else 1.0
        group["lr"] = learning_rate * group.get("lr_scale", 1.0) * factor


def record_lazyact(
    logger: Logger,
    primitive_steps: np.ndarray,
    alpha: float,
    decisions: int,
    gradient_steps: int,
    cost_value_losses: list[float],
) -> None:
    """
    Log the ``lazyact/*`` keys of one ``train()`` call.

    :param logger: The SB3 logger
    :param primitive_steps: n of each decision of the rollout
    :param alpha: The Lagrange multiplier
    :param decisions: Decisions (inferences) made in training so far
    :param gradient_steps: Gradient steps so far
    :param cost_value_losses: The cost critic's loss of each mini-batch
    """
    logger.record("lazyact/skip_ratio", skip_ratio(primitive_steps))
    logger.record("lazyact/mean_skip", float(np.mean(primitive_steps) - 1.0))
    logger.record("lazyact/alpha", alpha)
    logger.record("lazyact/decisions", decisions)
    logger.record("lazyact/gradient_steps", gradient_steps)
    logger.record("lazyact/cost_value_loss", safe_mean(cost_value_losses))


class PrimitiveStepProgressBar(ProgressBarCallback):
    """SB3's progress bar, advanced by the primitive steps each decision executed."""

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self._last_num_timesteps = self.model.num_timesteps

    def _on_step(self) -> bool:
        self.pbar.update(self.model.num_timesteps - self._last_num_timesteps)
        self._last_num_timesteps = self.model.num_timesteps
        return True


def callbacks_as_list(callback: MaybeCallback) -> list[BaseCallback]:
    """
    :param callback: What SB3's ``learn`` takes: None, a callback, a list of them, or a function
        ``(locals, globals) -> bool`` (wrapped in ``ConvertCallback``)
    :return: The callbacks, as a list
    """
    if isinstance(callback, list):
        return list(callback)
    if isinstance(callback, BaseCallback):
        return [callback]
    if callback is not None:
        return [ConvertCallback(callback)]
    return []


def walk_callbacks(callbacks: list[BaseCallback]) -> list[BaseCallback]:
    """
    :param callbacks: Callbacks given to ``learn``
    :return: The callbacks and, recursively, those inside ``CallbackList`` s and event callbacks (an
        ``EvalCallback``'s ``callback`` / ``callback_on_new_best``), parents before their children
    """
    found = []
    for callback in callbacks:
        found.append(callback)
        children = list(getattr(callback, "callbacks", []) or [])
        for name in ("callback", "callback_on_new_best"):
            child = getattr(callback, name, None)
            if isinstance(child, BaseCallback):
                children.append(child)
        found.extend(walk_callbacks(children))
    return found


class LazyAlgorithmMixin:
    """
    The read-outs and settings that make an algorithm lazy, shared by :class:`sb3_lazyact.LazyPPO` and
    :class:`sb3_lazyact.LazyMAPPO`. The algorithm provides ``lagrangian_callback``, ``policy``, ``trainable``,
    ``ent_coef``, ``skip_ent_coef``, ``vf_coef``, ``cost_vf_coef``, ``normalize_advantage``, ``logger`` and the
    counters ``_num_decisions`` and ``_n_gradient_steps``.
    """

    lagrangian_callback: LagrangianCallback
    policy: Any
    trainable: str
    ent_coef: float
    skip_ent_coef: float | Callable[[float], float]
    vf_coef: float
    cost_vf_coef: float
    normalize_advantage: bool
    batch_size: int
    n_epochs: int
    clip_range: Any
    _num_decisions: int
    _n_gradient_steps: int
    num_timesteps: int
    seed: int | None
    # skip_lr_decay / lr_decay: the last fraction of the constrained part of each learn() call over which the skip
    # head's / every parameter's learning rate falls to 0 (0: a constant rate; see skip_lr_factor and lr_factor); the
    # progress remaining at which that part began (None: not begun in this call; the name is that of the saved state)
    skip_lr_decay: float = 0.0
    lr_decay: float = 0.0
    _skip_lr_decay_start: float | None = None

    def _init_lazy_settings(self, arguments: Mapping[str, Any]) -> None:
        """
        Keep the settings of ``LAZY_PPO_SETTINGS`` (taken by name from the constructor's arguments) as attributes and
        start the counters of decisions and gradient steps at 0.

        :param arguments: The constructor's arguments, with the values it checked or defaulted (its ``locals()``)
        :raises KeyError: naming the arguments missing from ``arguments``
        """
        for name, value in _pick(arguments, LAZY_PPO_SETTINGS).items():
            setattr(self, name, value)
        self._num_decisions = 0
        self._n_gradient_steps = 0

    def _init_evaluation_budget(self, alpha_eval_episodes: int | None) -> None:
        """
        Start the budget of the evaluation episodes that ``alpha_measure="evaluation"`` and ``"calibrated"`` play (see
        :meth:`_measure_deployed_episodes`): ``EVAL_STEP_FRACTION`` of the primitive steps trained, or
        ``alpha_eval_episodes`` per adjustment. The budget and the last episode length measured are saved with the model.

        :param alpha_eval_episodes: Episodes per adjustment, or None for the budget
        """
        self.alpha_eval_episodes = alpha_eval_episodes
        self._eval_step_budget = 0.0
        self._eval_budget_timesteps = 0
        self._eval_episode_length: float | None = None

    def _check_evaluation_env(self) -> None:
        """
        Called by :meth:`learn` before training: an algorithm whose evaluation episodes need an env it may lack raises
        here (a ``ValueError`` naming what to pass) instead of at the first adjustment. Nothing by default.
        """

    def _play_deployed_episodes(self, n_episodes: int, seed: int) -> dict[str, Any]:
        """
        Play ``n_episodes`` episodes with the deployed policy (deterministic) in a new copy of the training env.

        :param n_episodes: Episodes to play
        :param seed: Seed of their resets
        :return: ``evaluate_lazy_policy``'s result with the episode lengths (``inferences``, ``steps``,
            ``skip_ratio``, ``mean_reward``, ``mean_length``, ``episode_lengths``)
        """
        raise NotImplementedError(f"{type(self).__name__} plays no evaluation episodes")

    def _measure_deployed_policy_if_due(self) -> None:
        """
        Before the multiplier's next adjustment: measure the deployed policy on evaluation episodes where the measure
        asks for them, the target is above 0 (at 0 alpha stays 0) and the policy trained since the last adjustment.
        """
        callback = self.lagrangian_callback
        if (
            callback.measure in EVALUATION_SKIP_RATIO_MEASURES
            and callback.target_skip_ratio > 0.0
            and self._n_gradient_steps > callback.previous_gradient_steps
        ):
            self._measure_deployed_episodes()

    def _measure_deployed_episodes(self) -> None:
        """
        Play episodes with the deployed policy (:meth:`_play_deployed_episodes`) and feed their decisions to the
        multiplier (``alpha_measure="evaluation"``: into its window; ``"calibrated"``: into its offset, see
        :meth:`sb3_lazyact.LagrangianCallback.record_evaluation`): ``alpha_eval_episodes`` of them, or as many as the
        evaluation budget holds (``EVAL_STEP_FRACTION`` of the primitive steps trained since the last evaluation plus
        what is left over, in episodes of the length last measured; one at first; none if it holds less than one
        episode, and then alpha waits for a later rollout). The resets are seeded from ``seed`` and ``num_timesteps``.
        """
        n_episodes = self.alpha_eval_episodes
        if n_episodes is None:
            # steps trained since the last check (learn(reset_num_timesteps=True) restarts the count at 0)
            trained = self.num_timesteps - self._eval_budget_timesteps
            if trained < 0:
                trained = self.num_timesteps
            self._eval_step_budget += EVAL_STEP_FRACTION * trained
            self._eval_budget_timesteps = self.num_timesteps
            length = self._eval_episode_length
            n_episodes = 1 if length is None else int(self._eval_step_budget // length)
            if n_episodes < 1:
                return
        seed = ((0 if self.seed is None else int(self.seed)) * 1_000_003 + int(self.num_timesteps)) % 2**31
        result = self._play_deployed_episodes(n_episodes, seed)
        if self.alpha_eval_episodes is None:
            self._eval_step_budget -= float(np.sum(result["episode_lengths"]))
            self._eval_episode_length = float(result["mean_length"])
        self.lagrangian_callback.record_evaluation(result["inferences"], result["steps"])
        logger = self.logger  # type: ignore[attr-defined]
        if self.lagrangian_callback.measure_offset is not None:
            logger.record("lazyact/measure_offset", self.lagrangian_callback.measure_offset)
        logger.record("lazyact/eval_skip_ratio", result["skip_ratio"])
        logger.record("lazyact/eval_ep_rew_mean", result["mean_reward"])

    @property
    def alpha(self) -> float:
        """The current Lagrange multiplier."""
        return self.lagrangian_callback.alpha

    @property
    def target_skip_ratio(self) -> float:
        """eps, the skip ratio the constraint asks for."""
        return self.lagrangian_callback.target_skip_ratio

    @property
    def num_decisions(self) -> int:
        """Decisions (network inferences; for several agents, actor rows: one per agent decision) made in training so far."""
        return self._num_decisions

    @property
    def current_skip_ent_coef(self) -> float:
        """The skip entropy coefficient the next update uses: ``skip_ent_coef``, or its schedule's value now."""
        return skip_ent_coef_value(self.skip_ent_coef, self._current_progress_remaining)  # type: ignore[attr-defined]

    def trainable_parameters(self) -> list[nn.Parameter]:
        """
        :return: The parameters the optimiser updates (see ``trainable``)
        """
        return trainable_parameters(self.policy, self.trainable)

    def _loss_coefficients(self, clip_range: float, **options: Any) -> LossCoefficients:
        # The loss settings the algorithm holds; ``options`` sets the others (factored, clip_range_vf, ...)
        return LossCoefficients(
            clip_range,
            ent_coef=self.ent_coef,
            skip_ent_coef=self.current_skip_ent_coef,
            vf_coef=self.vf_coef,
            cost_vf_coef=self.cost_vf_coef,
            normalize_advantage=self.normalize_advantage,
            **options,
        )

    def _build_lazy_optimizer(self) -> None:
        """
        Replace the policy's optimiser by one over the parameters ``trainable`` leaves trainable, in the two groups
        of :func:`lazy_parameter_groups` (the skip head at ``skip_lr_scale`` times the learning rate). The algorithm
        provides ``skip_lr_scale`` and SB3's ``lr_schedule``.
        """
        policy = self.policy
        groups = lazy_parameter_groups(policy, self.trainable, self.skip_lr_scale)  # type: ignore[attr-defined]
        learning_rate = self.lr_schedule(1)  # type: ignore[attr-defined]
        policy.optimizer = policy.optimizer_class(groups, lr=learning_rate, **policy.optimizer_kwargs)
        set_learning_rate(policy.optimizer, learning_rate)

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """
        Set the scheduled learning rate times :attr:`lr_factor`, times ``skip_lr_scale`` and :attr:`skip_lr_factor`
        as well for the skip head's parameter group.
        """
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            learning_rate = self._set_learning_rates(optimizer)
        self.logger.record("train/learning_rate", learning_rate)  # type: ignore[attr-defined]
        if self.skip_lr_decay:
            self.logger.record("train/skip_lr_factor", self.skip_lr_factor)  # type: ignore[attr-defined]

    def _set_learning_rates(self, optimizer: th.optim.Optimizer) -> float:
        """
        Set the optimiser's rates for the progress now (:func:`set_learning_rate`): the scheduled learning rate times
        :attr:`lr_factor`, and :attr:`skip_lr_factor` on the skip head's group.

        :param optimizer: The optimiser
        :return: The learning rate set (before the skip head's scale and factor)
        """
        learning_rate = self.lr_schedule(self._current_progress_remaining) * self.lr_factor  # type: ignore[attr-defined]
        set_learning_rate(optimizer, learning_rate, self.skip_lr_factor)
        return learning_rate

    def _in_pretraining(self) -> bool:
        """:return: Whether an unconstrained pre-training is still to run (LazyMAPPO's ``pretrain_fraction``); no here"""
        return False

    def _start_skip_lr_decay(self) -> None:
        """
        Begin the constrained part of this ``learn()`` call, over whose end the learning rates decay (``skip_lr_decay``,
        ``lr_decay``), here: at SB3's progress remaining now, ``1 - num_timesteps / total`` of the call (see
        :meth:`_constrained_decay_factor`). Called at the start of each ``learn()`` call that trains constrained
        from its first step, and at the end of the pre-training.
        """
        total_timesteps = self._total_timesteps  # type: ignore[attr-defined]
        self._skip_lr_decay_start = 1.0 - self.num_timesteps / total_timesteps if total_timesteps > 0 else 1.0

    def _constrained_decay_factor(self, fraction: float) -> float:
        """
        The factor of a learning rate annealed over the last ``fraction`` ``f`` of the constrained part of a
        ``learn()`` call: ``min(1, progress_remaining / (f * progress_at_its_start))`` (SB3's progress remaining), 1
        over the first ``1 - f`` of the constrained part, then falling linearly to 0 at the call's end (``f = 1``: from
        where the constrained part starts). 1 in the pre-training, at target 0 and at ``f = 0``.

        :param fraction: ``f``
        :return: The factor, in ``[0, 1]``
        """
        start = self._skip_lr_decay_start
        if fraction <= 0.0 or start is None or start <= 0.0 or self.lagrangian_callback.target_skip_ratio <= 0.0:
            return 1.0
        progress = self._current_progress_remaining  # type: ignore[attr-defined]
        return min(1.0, max(0.0, progress / (fraction * start)))

    @property
    def skip_lr_factor(self) -> float:
        """
        The factor of the skip head's learning rate (on top of ``skip_lr_scale`` and :attr:`lr_factor`):
        :meth:`_constrained_decay_factor` of ``skip_lr_decay``.
        """
        return self._constrained_decay_factor(float(self.skip_lr_decay))

    @property
    def lr_factor(self) -> float:
        """
        The factor of every parameter group's learning rate (on top of the ``learning_rate`` schedule):
        :meth:`_constrained_decay_factor` of ``lr_decay``.
        """
        return self._constrained_decay_factor(float(self.lr_decay))

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        # the constrained part of this call starts now, unless a pre-training runs first (its end starts it)
        self._skip_lr_decay_start = None
        if not self._in_pretraining():
            self._start_skip_lr_decay()
        return result

    def _record_lazyact(self, primitive_steps: np.ndarray, cost_value_losses: list[float]) -> None:
        record_lazyact(
            self.logger,  # type: ignore[attr-defined]
            primitive_steps,
            self.alpha,
            self._num_decisions,
            self._n_gradient_steps,
            cost_value_losses,
        )

    def learn(
        self: SelfLazyAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfLazyAlgorithm:
        """
        Train for ``total_timesteps`` primitive steps of the (vectorised) env, rounded up to whole rollouts, as
        SB3's ``learn``. With ``reset_num_timesteps=False`` training resumes where it stopped: the envs, the pending
        decisions, the counters, alpha and the optimiser carry on.

        :param total_timesteps: Primitive steps (summed over the env copies)
        :param callback: SB3 callback(s), called once per step of the vectorised env
        :param log_interval: Dump the logger every ``log_interval`` rollouts
        :param tb_log_name: TensorBoard run name (default: the class name, e.g. ``"LazyMAPPO"``)
        :param reset_num_timesteps: Restart the step and decision counters and the envs
        :param progress_bar: Show SB3's progress bar (tqdm and rich), in primitive steps
        :return: self
        """
        self._check_evaluation_env()
        if reset_num_timesteps:  # the decision count restarts with SB3's step count
            self._num_decisions = 0
        return super().learn(  # type: ignore[misc]
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=type(self).__name__ if tb_log_name is None else tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
