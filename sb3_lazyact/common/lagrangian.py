"""The Lagrange multiplier that enforces the skip-ratio constraint, as an SB3 callback."""

from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_lazyact.common.validation import check_non_negative_float
from sb3_lazyact.common.wrappers import LAZYACT_INFO_KEY


def skip_ratio(primitive_steps: np.ndarray | list[int]) -> float:
    """
    Skip ratio of a batch of decisions: ``sum(n_t - 1) / sum(n_t)``, n_t the primitive steps of decision t.

    :param primitive_steps: Primitive steps executed by each decision
    :return: The fraction of primitive states at which no network ran (0.0 for an empty batch)
    """
    steps = np.asarray(primitive_steps, dtype=np.int64)
    total = int(steps.sum())
    if total == 0:
        return 0.0
    return float((total - len(steps)) / total)


def check_target_skip_ratio(target_skip_ratio: Any, max_skip: int) -> float:
    """
    Validate the skip-ratio target eps: it must be in ``[0, K / (K + 1))`` (K / (K + 1) is the ceiling).

    :param target_skip_ratio: Value given by the user
    :param max_skip: Largest skip length K
    :return: The target as a float
    """
    ceiling = max_skip / (max_skip + 1)
    if (
        isinstance(target_skip_ratio, bool)
        or not isinstance(target_skip_ratio, (int, float, np.floating))
        or not (0.0 <= target_skip_ratio < ceiling or target_skip_ratio == 0.0)
    ):
        raise ValueError(
            f"target_skip_ratio must be a float in [0, max_skip / (max_skip + 1)) = [0, {ceiling:.4g}) "
            f"for max_skip={max_skip}, got {target_skip_ratio!r}"
        )
    return float(target_skip_ratio)


SKIP_RATIO_MEASURES = ("sampled", "deployed", "evaluation", "calibrated")
# the measures an algorithm can feed from its own rollouts; "evaluation" and "calibrated" need an algorithm that runs
# evaluation episodes for the multiplier (LazyMAPPO)
ROLLOUT_SKIP_RATIO_MEASURES = ("sampled", "deployed")
EVALUATION_SKIP_RATIO_MEASURES = ("evaluation", "calibrated")
# the measures whose window counts the deployed policy's skip lengths at the training decision states
DEPLOYED_SKIP_MEASURES = ("deployed", "calibrated")
# measure="calibrated": the weight of the newest evaluation in the running offset (an exponential moving average over
# about the last 1 / OFFSET_EMA_WEIGHT evaluations; the first ones are averaged with equal weights)
OFFSET_EMA_WEIGHT = 0.1


class LagrangianCallback(BaseCallback):
    """
    Dual ascent on the multiplier alpha of the constraint ``skip_ratio >= target_skip_ratio``:

    ``alpha <- max(0, alpha + alpha_lr * scale * (target_skip_ratio - SR))``

    applied once per ``update_interval`` optimiser (gradient) steps of the algorithm, SR being the
    skip ratio of the decisions collected since the previous adjustment. The check runs at the start of
    each rollout, after the previous ``train()``; if several intervals elapsed, the rule is applied once per
    interval with the same SR. Its state (alpha and all counters) is saved with the model.

    ``scale`` can make the multiplier's speed independent of the batch settings. With ``per_rollout=True``
    it is ``update_interval / G``, G the gradient steps of the last ``train()`` (``n_epochs x``
    the mini-batches of one rollout, fewer if ``target_kl`` stopped it early): there are ``G /
    update_interval`` adjustments per rollout, so alpha moves by ``alpha_lr * (eps - SR)`` per rollout on
    every configuration, the same unit in which PPO's clipping bounds how far the policy itself moves. A
    configuration with fewer than ``update_interval`` gradient steps per rollout is adjusted once per rollout
    (``scale = 1``) rather than once per several rollouts in a larger step: a rollout is where a new skip ratio
    is measured, and the larger, later step on an older measurement made the loop oscillate (measured on
    simple_spread with LazyMAPPO's defaults, 10 gradient steps per rollout: alpha swung between -8 and +7 and the
    deployed skip ratio ended at 0.17 for a target of 0.4; adjusted every rollout, alpha stayed within +-1).
    Without it (``per_rollout=False``, the default: ``scale = 1``) alpha moves ``G / update_interval`` times as fast on a
    configuration with G gradient steps per rollout (6 adjustments per rollout with 8 envs x 512 decisions
    and 10 epochs of 64, one per 5 rollouts with 8 x 16 decisions and 20 epochs of 128).

    ``tolerance`` makes the constraint a band, ``eps <= SR <= eps + tolerance``: two constraints, each with the
    paper's multiplier, and alpha is their sum. The lower one, ``alpha_lower >= 0``, follows the rule above on
    ``eps - SR``; the upper one, ``alpha_upper <= 0``, its mirror ``alpha_upper <- min(0, alpha_upper + alpha_lr *
    scale * (eps + tolerance - SR))``. A negative alpha makes skipping cost reward, so a policy whose reward pushes it
    past the band is held at its upper edge (the Lagrangian advantage divides by ``1 + |alpha|``); as soon as the skip
    ratio is back under the upper edge the upper multiplier unwinds, in proportion to the distance, so it cannot keep
    pushing the ratio down through the band and below the target (the wind-up of a single multiplier that holds
    still inside the band). Without it (None) the constraint is one-sided and alpha stays at or above 0, as in the
    paper; at target 0 there is no band either (training is unconstrained).

    :param target_skip_ratio: eps, the skip ratio to reach at least
    :param alpha_lr: eta, the step size of the multiplier (per rollout at unit error, see ``per_rollout``)
    :param update_interval: Gradient steps between two adjustments (the paper: 100)
    :param initial_alpha: Starting value of alpha
    :param per_rollout: Scale each adjustment so that alpha moves ``alpha_lr * (eps - SR)`` per rollout
    :param tolerance: Width of the band above the target the skip ratio is held in (None: no upper edge)
    :param measure: Which skip ratio SR is: ``"sampled"``, that of the skip lengths the training policy drew
        (the primitive steps its decisions ran); ``"deployed"``, that of the skip lengths the deployed policy
        (``predict(deterministic=True)``, the policy's ``deterministic_skip`` rule) would have taken at the same
        decision states, read from the algorithm's ``deployed_skips`` (LazyPPO's rollout collection provides them;
        an algorithm that does not falls back to the sampled ratio); ``"evaluation"``, that of whole episodes
        played by the deployed policy, which the algorithm runs and feeds in with :meth:`record_evaluation` (the
        callback itself records nothing then; LazyMAPPO's ``alpha_eval_episodes``); ``"calibrated"``, the
        ``"deployed"`` ratio of the decisions since the previous adjustment plus the running offset between the
        two: each evaluation (:meth:`record_evaluation`) measures ``offset = SR_evaluation - SR_deployed`` against
        the window it closes, and the offset is their exponential moving average (weight ``OFFSET_EMA_WEIGHT``
        = 0.1 per evaluation, ``1 / n`` for the first n < 10). The deployed ratio at the training states is
        measured over thousands of decisions per rollout but is biased where the deployed policy reaches other
        states than the training one; a few evaluation episodes measure the deployed policy in its own states but
        swing by +-0.1 from one adjustment to the next (measured on simple_spread: 3 episodes per adjustment, 0.11
        to 0.37 around a target of 0.2, and alpha never settled). The bias changes slowly, so averaging it over
        many evaluations keeps the evaluation's answer with the rollout's noise
    :param verbose: Verbosity level
    """

    def __init__(
        self,
        target_skip_ratio: float,
        alpha_lr: float = 0.05,
        update_interval: int = 100,
        initial_alpha: float = 0.0,
        per_rollout: bool = False,
        tolerance: float | None = None,
        measure: str = "sampled",
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if (
            isinstance(target_skip_ratio, bool)
            or not isinstance(target_skip_ratio, (int, float))
            or not 0.0 <= target_skip_ratio < 1.0
        ):
            raise ValueError(f"target_skip_ratio must be a float in [0, 1), got {target_skip_ratio!r}")
        check_non_negative_float("alpha_lr", alpha_lr, "the multiplier's step size")
        if isinstance(update_interval, bool) or not isinstance(update_interval, (int, np.integer)) or update_interval < 1:
            raise ValueError(f"alpha_update_interval must be an int >= 1 (gradient steps), got {update_interval!r}")
        check_non_negative_float("initial_alpha", initial_alpha, "the multiplier's starting value")
        self.target_skip_ratio = float(target_skip_ratio)
        self.alpha_lr = float(alpha_lr)
        self.update_interval = int(update_interval)
        # alpha = alpha_lower + alpha_upper: the multipliers of SR >= eps (>= 0) and SR <= eps + tolerance (<= 0)
        self.alpha_lower = float(initial_alpha)
        self.alpha_upper = 0.0
        self.per_rollout = bool(per_rollout)
        if tolerance is not None:
            tolerance = check_non_negative_float("skip_ratio_tolerance", tolerance, "the width of the band above the target")
        self.tolerance = tolerance
        if measure not in SKIP_RATIO_MEASURES:
            raise ValueError(f"alpha_measure must be one of {SKIP_RATIO_MEASURES}, got {measure!r}")
        self.measure = measure
        # Gradient steps seen at the previous check and those of the last train() (G)
        self.previous_gradient_steps = 0
        self.rollout_gradient_steps = 0
        # Number of adjustments applied so far
        self.n_adjustments = 0
        # Decisions and primitive steps since the previous adjustment
        self.window_decisions = 0
        self.window_steps = 0
        # Skip ratio used by the last adjustment
        self.last_skip_ratio = float("nan")
        # measure="calibrated": the running offset SR_evaluation - SR_deployed (None before the first evaluation) and
        # the number of evaluations it averages
        self.measure_offset: float | None = None
        self.n_offset_measurements = 0

    def record(self, primitive_steps: np.ndarray | list[int]) -> None:
        """
        Count decisions into the current measurement window.

        :param primitive_steps: Primitive steps executed by each decision
        """
        steps = np.asarray(primitive_steps, dtype=np.int64)
        self.window_decisions += len(steps)
        self.window_steps += int(steps.sum())

    def record_decisions(self, primitive_steps: np.ndarray | list[int], deployed_skips: Any = None) -> None:
        """
        Count a rollout's decisions into the current measurement window by what the measure acts on: with
        ``"deployed"`` or ``"calibrated"`` the ``k + 1`` states each deployed skip length ``k`` would span (where
        ``deployed_skips`` is given), otherwise the primitive steps the decisions ran; nothing with ``"evaluation"``,
        whose window counts evaluation episodes (:meth:`record_evaluation`).

        :param primitive_steps: Primitive steps executed by each decision
        :param deployed_skips: The skip length the deployed policy would choose at each decision's state, or None
        """
        if self.measure == "evaluation":
            return
        if self.measure in DEPLOYED_SKIP_MEASURES and deployed_skips is not None:
            self.record(np.asarray(deployed_skips, dtype=np.int64).reshape(-1) + 1)
        else:
            self.record(primitive_steps)

    def record_totals(self, decisions: int, primitive_steps: int) -> None:
        """
        Count decisions into the current measurement window by their totals (e.g. those of evaluation episodes).

        :param decisions: Number of decisions
        :param primitive_steps: Primitive steps they executed together
        """
        self.window_decisions += int(decisions)
        self.window_steps += int(primitive_steps)

    def record_evaluation(self, decisions: int, primitive_steps: int) -> None:
        """
        Feed in the decisions of evaluation episodes played by the deployed policy. With ``measure="evaluation"``
        they are counted into the window (:meth:`record_totals`); with ``"calibrated"`` they update the running
        offset between their skip ratio and the window's (see ``measure``; nothing if either is empty); with the
        other measures they are ignored.

        :param decisions: Number of decisions (inferences) of the episodes
        :param primitive_steps: Primitive (agent-)steps they executed together
        """
        if self.measure == "evaluation":
            self.record_totals(decisions, primitive_steps)
            return
        if self.measure != "calibrated" or primitive_steps <= 0 or self.window_steps == 0:
            return
        sample = (primitive_steps - decisions) / primitive_steps - self.window_skip_ratio
        self.n_offset_measurements += 1
        if self.measure_offset is None:
            self.measure_offset = float(sample)
        else:
            weight = max(OFFSET_EMA_WEIGHT, 1.0 / self.n_offset_measurements)
            self.measure_offset += weight * (float(sample) - self.measure_offset)

    @property
    def window_skip_ratio(self) -> float:
        """Skip ratio of the decisions since the previous adjustment."""
        if self.window_steps == 0:
            return 0.0
        return (self.window_steps - self.window_decisions) / self.window_steps

    @property
    def measured_skip_ratio(self) -> float:
        """
        SR, the skip ratio the next adjustment acts on: that of the window, plus the running offset with
        ``measure="calibrated"`` (once an evaluation measured it), clipped to ``[0, 1]``.
        """
        ratio = self.window_skip_ratio
        if self.measure == "calibrated" and self.measure_offset is not None:
            ratio = min(1.0, max(0.0, ratio + self.measure_offset))
        return ratio

    @property
    def alpha(self) -> float:
        """The multiplier of the Lagrangian: ``alpha_lower + alpha_upper``."""
        return self.alpha_lower + self.alpha_upper

    @alpha.setter
    def alpha(self, value: float) -> None:
        # A value set from outside (a restart, a test) goes to the multiplier of its sign
        self.alpha_lower, self.alpha_upper = max(0.0, float(value)), min(0.0, float(value))

    def lower_error(self, measured_skip_ratio: float) -> float:
        """
        :param measured_skip_ratio: SR
        :return: ``eps - SR``, the error of the constraint ``SR >= eps``
        """
        return self.target_skip_ratio - measured_skip_ratio

    def upper_error(self, measured_skip_ratio: float) -> float:
        """
        :param measured_skip_ratio: SR
        :return: ``eps + tolerance - SR``, the error of the band's upper edge (0 without a band)
        """
        if not self.has_band:
            return 0.0
        return self.target_skip_ratio + self.tolerance - measured_skip_ratio

    def constraint_error(self, measured_skip_ratio: float) -> float:
        """
        :param measured_skip_ratio: SR
        :return: ``eps - SR`` without a tolerance; with one, the distance to the band ``[eps, eps + tolerance]``
            (positive below it, negative above it, 0 inside it)
        """
        if not self.has_band or measured_skip_ratio < self.target_skip_ratio:
            return self.target_skip_ratio - measured_skip_ratio
        return min(0.0, self.target_skip_ratio + self.tolerance - measured_skip_ratio)

    @property
    def has_band(self) -> bool:
        """Whether the constraint is a band: a tolerance is set and the target is above 0 (target 0 is unconstrained)."""
        return self.tolerance is not None and self.target_skip_ratio > 0.0

    def update_alpha(self, measured_skip_ratio: float, scale: float = 1.0) -> float:
        """
        One application of the update rule.

        :param measured_skip_ratio: SR
        :param scale: Factor of the step size (see ``per_rollout``)
        :return: The new alpha
        """
        step = self.alpha_lr * scale
        self.alpha_lower = max(0.0, self.alpha_lower + step * self.lower_error(measured_skip_ratio))
        if self.has_band:
            self.alpha_upper = min(0.0, self.alpha_upper + step * self.upper_error(measured_skip_ratio))
        return self.alpha

    @property
    def step_scale(self) -> float:
        """The factor of ``alpha_lr`` in one adjustment: ``update_interval / G`` per rollout, else 1."""
        if not self.per_rollout or self.rollout_gradient_steps <= 0:
            return 1.0
        return self.update_interval / self.rollout_gradient_steps

    def start_at(self, gradient_steps: int) -> None:
        """
        Begin the constraint at this point of training, the end of an unconstrained phase in which the multiplier was
        not consulted (LazyMAPPO's ``pretrain_fraction``): no adjustment is due for the gradient steps before it (they
        count as adjusted) and the measurement window starts empty. alpha is left as it is.

        :param gradient_steps: Total gradient steps of the algorithm so far
        """
        self.previous_gradient_steps = int(gradient_steps)
        self.n_adjustments = int(gradient_steps) // self.update_interval
        self.window_decisions = 0
        self.window_steps = 0

    def maybe_update(self, gradient_steps: int) -> bool:
        """
        Apply the rule once per ``update_interval`` gradient steps elapsed since the last adjustment.

        :param gradient_steps: Total gradient steps of the algorithm so far
        :return: Whether alpha was adjusted
        """
        trained = gradient_steps > self.previous_gradient_steps
        if trained:
            self.rollout_gradient_steps = gradient_steps - self.previous_gradient_steps
        self.previous_gradient_steps = gradient_steps
        due = gradient_steps // self.update_interval - self.n_adjustments
        scale = self.step_scale
        if self.per_rollout and trained and due <= 0 and self.rollout_gradient_steps < self.update_interval:
            # fewer gradient steps per rollout than update_interval: once per rollout, by alpha_lr * error (waiting
            # for the interval would only act later, in a larger step, on a skip ratio measured longer ago)
            due, scale = 1, 1.0
        if due <= 0 or self.window_steps == 0:
            return False
        measured = self.measured_skip_ratio
        for _ in range(due):
            self.update_alpha(measured, scale)
        self.n_adjustments += due
        self.last_skip_ratio = measured
        self.window_decisions = 0
        self.window_steps = 0
        if self.verbose >= 1:
            print(
                f"LagrangianCallback: skip ratio {measured:.3f} (target {self.target_skip_ratio}), alpha -> {self.alpha:.4f}"
            )
        return True

    def _on_step(self) -> bool:
        infos = self.locals.get("infos", [])
        self.record_decisions(
            [info[LAZYACT_INFO_KEY]["steps"] for info in infos if LAZYACT_INFO_KEY in info],
            self.locals.get("deployed_skips"),
        )
        return True

    def _on_rollout_start(self) -> None:
        if self.maybe_update(int(getattr(self.model, "_n_gradient_steps", 0))):
            self.logger.record("lazyact/alpha_skip_ratio", self.last_skip_ratio)
        self.logger.record("lazyact/alpha", self.alpha)

    def __getstate__(self) -> dict[str, Any]:
        # Save the multiplier's state, not the references to the model and its environment
        state = self.__dict__.copy()
        for name in ("model", "locals", "globals", "parent"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        # Models saved before per_rollout existed adjusted alpha by alpha_lr per adjustment
        self.__dict__.update(
            {
                "per_rollout": False,
                "previous_gradient_steps": 0,
                "rollout_gradient_steps": 0,
                "tolerance": None,
                "measure": "sampled",
                "measure_offset": None,
                "n_offset_measurements": 0,
            }
        )
        state = dict(state)
        # Models saved before the band had two multipliers kept one alpha (of either sign): it goes to the one of its sign
        legacy_alpha = state.pop("alpha", None)
        self.__dict__.update(state)
        if legacy_alpha is not None and "alpha_lower" not in state:
            self.alpha = legacy_alpha
        self.locals = {}
        self.globals = {}
        self.parent = None


class PIDLagrangianCallback(LagrangianCallback):
    """
    PID Lagrangian (Stooke, Achiam, Abbeel, ICML 2020), on the error ``e = target_skip_ratio - SR``:

    ``I <- max(0, I + ki * e)``, ``alpha = max(0, kp * e + I + kd * max(0, e - e_prev))``

    With ``kp = kd = 0`` it is the plain rule of :class:`LagrangianCallback` with ``alpha_lr = ki``. The
    proportional term reacts to the current violation without the integrator's wind-up, which damps the
    overshoot of the skip ratio past the target. With a band, the upper edge has its own controller, the mirror
    image on ``e_upper = eps + tolerance - SR`` (``I_upper <= 0``, ``alpha_upper = min(0, kp * e_upper + I_upper +
    kd * min(0, e_upper - e_upper_prev))``), and alpha is the sum of the two (see :class:`LagrangianCallback`).

    :param target_skip_ratio: eps
    :param kp: Proportional gain
    :param ki: Integral gain (the plain rule's ``alpha_lr``)
    :param kd: Derivative gain (on increases of the violation only)
    :param update_interval: Gradient steps between two adjustments
    :param initial_alpha: Starting value of the integral term (and so of alpha)
    :param per_rollout: Scale the integral gain as :class:`LagrangianCallback` scales ``alpha_lr``
    :param tolerance: Hold the skip ratio in ``[eps, eps + tolerance]`` (see :class:`LagrangianCallback`)
    :param measure: Which skip ratio the error is taken on (see :class:`LagrangianCallback`)
    :param verbose: Verbosity level
    """

    def __init__(
        self,
        target_skip_ratio: float,
        kp: float = 1.0,
        ki: float = 0.05,
        kd: float = 0.0,
        update_interval: int = 100,
        initial_alpha: float = 0.0,
        per_rollout: bool = False,
        tolerance: float | None = None,
        measure: str = "sampled",
        verbose: int = 0,
    ) -> None:
        super().__init__(
            target_skip_ratio,
            alpha_lr=ki,
            update_interval=update_interval,
            initial_alpha=initial_alpha,
            per_rollout=per_rollout,
            tolerance=tolerance,
            measure=measure,
            verbose=verbose,
        )
        for name, value in (("kp", kp), ("kd", kd)):
            check_non_negative_float(name, value)
        self.kp = float(kp)
        self.kd = float(kd)
        # The integral terms of the lower (>= 0) and upper (<= 0) controllers, and their previous errors
        self.integral_lower = float(initial_alpha)
        self.integral_upper = 0.0
        self.previous_error: float | None = None
        self.previous_upper_error: float | None = None

    @property
    def integral(self) -> float:
        """The integral term: ``integral_lower + integral_upper``."""
        return self.integral_lower + self.integral_upper

    @integral.setter
    def integral(self, value: float) -> None:
        self.integral_lower, self.integral_upper = max(0.0, float(value)), min(0.0, float(value))

    def update_alpha(self, measured_skip_ratio: float, scale: float = 1.0) -> float:
        """
        One PID step (of each controller, with a band).

        :param measured_skip_ratio: SR
        :param scale: Factor of the integral gain (see ``per_rollout``)
        :return: The new alpha
        """
        gain = self.alpha_lr * scale
        error = self.lower_error(measured_skip_ratio)
        self.integral_lower, self.alpha_lower = self._controller_step(
            error, self.integral_lower, self.previous_error, gain, max
        )
        self.previous_error = error
        if self.has_band:
            error = self.upper_error(measured_skip_ratio)
            self.integral_upper, self.alpha_upper = self._controller_step(
                error, self.integral_upper, self.previous_upper_error, gain, min
            )
            self.previous_upper_error = error
        return self.alpha

    def _controller_step(
        self, error: float, integral: float, previous_error: float | None, gain: float, clamp: Callable[[float, float], float]
    ) -> tuple[float, float]:
        """
        One PID step of one edge's controller, clamped to its sign.

        :param error: The edge's error now
        :param integral: Its integral term
        :param previous_error: Its error at the previous step (None: no derivative term yet)
        :param gain: The integral gain of this step
        :param clamp: ``max`` for the lower edge (terms >= 0), ``min`` for the upper one (terms <= 0)
        :return: The new integral term and the edge's multiplier
        """
        integral = clamp(0.0, integral + gain * error)
        derivative = 0.0 if previous_error is None else clamp(0.0, error - previous_error)
        return integral, clamp(0.0, self.kp * error + integral + self.kd * derivative)

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        legacy_integral = state.pop("integral", None)
        self.__dict__.setdefault("previous_upper_error", None)
        super().__setstate__(state)
        if legacy_integral is not None and "integral_lower" not in state:
            self.integral = legacy_integral


def check_skip_ratio_measure(measure: Any, allowed_measures: tuple[str, ...] = ROLLOUT_SKIP_RATIO_MEASURES) -> str:
    """
    :param measure: The ``alpha_measure`` argument of an algorithm
    :param allowed_measures: Those the algorithm supports
    :return: ``measure``
    :raises ValueError: if it is not one of them (``"evaluation"``: the message names the algorithm that has it)
    """
    if measure not in allowed_measures:
        hint = ""
        if measure in SKIP_RATIO_MEASURES:
            hint = (
                "; 'evaluation' and 'calibrated' need an algorithm that plays evaluation episodes for the multiplier "
                "(LazyMAPPO); "
                "'deployed' measures the deployed policy at the training decision states"
            )
        raise ValueError(f"alpha_measure must be one of {allowed_measures}, got {measure!r}{hint}")
    return measure


def make_lagrangian_callback(
    target_skip_ratio: float,
    max_skip: int,
    alpha_lr: float,
    update_interval: int,
    initial_alpha: float = 0.0,
    alpha_kp: float = 0.0,
    alpha_kd: float = 0.0,
    per_rollout: bool = False,
    tolerance: float | None = None,
    measure: str = "sampled",
    allowed_measures: tuple[str, ...] = ROLLOUT_SKIP_RATIO_MEASURES,
) -> LagrangianCallback:
    """
    Build the multiplier an algorithm uses from its constructor arguments: a :class:`PIDLagrangianCallback`
    (integral gain ``alpha_lr``) when ``alpha_kp`` or ``alpha_kd`` is non-zero, else a :class:`LagrangianCallback`.

    :param target_skip_ratio: eps, checked against the ceiling ``max_skip / (max_skip + 1)``
    :param max_skip: Largest skip length K
    :param alpha_lr: Step size (integral gain) of the multiplier
    :param update_interval: Gradient steps between two adjustments
    :param initial_alpha: Starting value of alpha
    :param alpha_kp: Proportional gain of the PID variant
    :param alpha_kd: Derivative gain of the PID variant
    :param per_rollout: Scale each adjustment so that alpha moves ``alpha_lr * (eps - SR)`` per rollout (see
        :class:`LagrangianCallback`)
    :param tolerance: Width of the band above the target (see :class:`LagrangianCallback`; None: one-sided)
    :param measure: ``"sampled"``, ``"deployed"``, ``"evaluation"`` or ``"calibrated"`` skip ratio (see
        :class:`LagrangianCallback`)
    :param allowed_measures: The measures the algorithm supports (``"evaluation"`` and ``"calibrated"`` only where it
        runs evaluation episodes for the multiplier)
    :return: The callback
    :raises ValueError: for a measure the algorithm does not support (``alpha_measure`` in the message)
    """
    check_skip_ratio_measure(measure, allowed_measures)
    target_skip_ratio = check_target_skip_ratio(target_skip_ratio, max_skip)
    alpha_kp = check_non_negative_float("alpha_kp", alpha_kp, "proportional gain")
    alpha_kd = check_non_negative_float("alpha_kd", alpha_kd, "derivative gain")
    if alpha_kp or alpha_kd:
        return PIDLagrangianCallback(
            target_skip_ratio=target_skip_ratio,
            kp=alpha_kp,
            ki=alpha_lr,
            kd=alpha_kd,
            update_interval=update_interval,
            initial_alpha=initial_alpha,
            per_rollout=per_rollout,
            tolerance=tolerance,
            measure=measure,
        )
    return LagrangianCallback(
        target_skip_ratio=target_skip_ratio,
        alpha_lr=alpha_lr,
        update_interval=update_interval,
        initial_alpha=initial_alpha,
        per_rollout=per_rollout,
        tolerance=tolerance,
        measure=measure,
    )


def resolve_lagrangian_callback(
    lagrangian_callback: LagrangianCallback | None, target_skip_ratio: float, max_skip: int, **settings: Any
) -> LagrangianCallback:
    """
    The multiplier of an algorithm: the user's own callback, checked, or one built by :func:`make_lagrangian_callback`.

    :param lagrangian_callback: The ``lagrangian_callback`` argument of the algorithm, or None
    :param target_skip_ratio: eps (used when building one)
    :param max_skip: K, against which the target is checked
    :param settings: The other arguments of :func:`make_lagrangian_callback`
    :return: The callback
    :raises TypeError: for a ``lagrangian_callback`` that is not a :class:`LagrangianCallback`
    """
    if lagrangian_callback is None:
        return make_lagrangian_callback(target_skip_ratio, max_skip, **settings)
    if not isinstance(lagrangian_callback, LagrangianCallback):
        raise TypeError(f"lagrangian_callback must be a LagrangianCallback, got {type(lagrangian_callback).__name__}")
    check_target_skip_ratio(lagrangian_callback.target_skip_ratio, max_skip)
    check_skip_ratio_measure(lagrangian_callback.measure, settings.get("allowed_measures", ROLLOUT_SKIP_RATIO_MEASURES))
    return lagrangian_callback
