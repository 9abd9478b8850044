import numpy as np
import pytest

from sb3_lazyact import LagrangianCallback, skip_ratio
from sb3_lazyact.common.lagrangian import check_target_skip_ratio


def test_skip_ratio_accounting():
    # decisions of 1, 4 and 5 primitive steps: 10 states, 3 inferences, 7 skipped
    assert skip_ratio([1, 4, 5]) == pytest.approx(0.7)
    assert skip_ratio([1, 1, 1]) == 0.0
    assert skip_ratio([]) == 0.0


def test_update_rule_and_clamp_at_zero():
    callback = LagrangianCallback(target_skip_ratio=0.8, alpha_lr=0.5, update_interval=100)
    assert callback.update_alpha(0.2) == pytest.approx(0.3)  # 0 + 0.5 * (0.8 - 0.2)
    assert callback.update_alpha(0.6) == pytest.approx(0.4)
    assert callback.update_alpha(1.0) == pytest.approx(0.3)
    assert callback.update_alpha(2.0) == 0.0  # max(0, 0.3 - 0.6)


def test_alpha_moves_once_per_interval_of_gradient_steps_with_the_window_skip_ratio():
    callback = LagrangianCallback(
        target_skip_ratio=0.5, alpha_lr=1.0, update_interval=100, initial_alpha=0.1, per_rollout=False
    )
    callback.record([1, 1, 2])  # SR = 1/4
    assert not callback.maybe_update(99)
    assert callback.alpha == pytest.approx(0.1)
    assert callback.maybe_update(100)
    assert callback.alpha == pytest.approx(0.35)
    assert callback.window_steps == 0 and callback.window_decisions == 0
    # No new interval elapsed: nothing happens even with new data
    callback.record([4])
    assert not callback.maybe_update(150)
    # Two intervals elapsed at once: the rule is applied twice with the same measurement (SR = 3/4)
    assert callback.maybe_update(300)
    assert callback.alpha == pytest.approx(0.35 - 0.25 - 0.25 if 0.35 - 0.5 > 0 else 0.0)
    assert callback.n_adjustments == 3
    assert callback.last_skip_ratio == pytest.approx(0.75)


@pytest.mark.parametrize("gradient_steps_per_rollout", [20, 80, 480])
def test_per_rollout_alpha_moves_alpha_lr_times_the_error_per_rollout_on_any_batch_settings(gradient_steps_per_rollout):
    # 10 rollouts at SR 0.25 below a target of 0.5: alpha rises by 10 * alpha_lr * 0.25 whatever G is
    callback = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=0.4, update_interval=100, per_rollout=True)
    gradient_steps = 0
    for _ in range(10):
        callback.record([1, 1, 2])
        gradient_steps += gradient_steps_per_rollout
        callback.maybe_update(gradient_steps)
    assert callback.alpha == pytest.approx(10 * 0.4 * 0.25)
    unscaled = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=0.4, update_interval=100, per_rollout=False)
    unscaled.record([1, 1, 2])
    unscaled.maybe_update(10 * gradient_steps_per_rollout)
    assert unscaled.alpha == pytest.approx(10 * gradient_steps_per_rollout // 100 * 0.4 * 0.25)


def test_per_rollout_adjusts_every_rollout_when_a_rollout_has_fewer_gradient_steps_than_the_interval():
    # 20 gradient steps per rollout, interval 100: each rollout moves alpha by alpha_lr * (eps - SR) at once, not
    # five times as much every fifth rollout
    callback = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=0.4, update_interval=100, per_rollout=True)
    for rollout in range(1, 4):
        callback.record([1, 1, 2])
        callback.maybe_update(20 * rollout)
        assert callback.n_adjustments == rollout
        assert callback.alpha == pytest.approx(rollout * 0.4 * 0.25)
    # no train() since the last check (no new gradient steps): no adjustment
    callback.record([1, 1, 2])
    assert not callback.maybe_update(60)
    # the paper's rule (per_rollout=False) keeps the interval
    unscaled = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=0.4, update_interval=100, per_rollout=False)
    unscaled.record([1, 1, 2])
    assert not unscaled.maybe_update(20)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(target_skip_ratio=1.0), "target_skip_ratio"),
        (dict(target_skip_ratio=-0.1), "target_skip_ratio"),
        (dict(target_skip_ratio=0.5, alpha_lr=-1.0), "alpha_lr"),
        (dict(target_skip_ratio=0.5, update_interval=0), "alpha_update_interval"),
        (dict(target_skip_ratio=0.5, update_interval=2.5), "alpha_update_interval"),
        (dict(target_skip_ratio=0.5, initial_alpha=-1.0), "initial_alpha"),
    ],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        LagrangianCallback(**kwargs)


def test_target_ceiling_depends_on_max_skip():
    assert check_target_skip_ratio(0.85, 9) == 0.85
    with pytest.raises(ValueError, match=r"target_skip_ratio.*\[0, 0.9\).*max_skip=9.*got 0.9"):
        check_target_skip_ratio(0.9, 9)
    with pytest.raises(ValueError, match="max_skip=0"):
        check_target_skip_ratio(0.1, 0)
    assert check_target_skip_ratio(0.0, 0) == 0.0
    assert np.isnan(LagrangianCallback(0.5).last_skip_ratio)


def test_pid_lagrangian():
    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback

    pid = PIDLagrangianCallback(target_skip_ratio=0.5, kp=2.0, ki=0.5, kd=1.0)
    # e = 0.5: I = 0.25, P = 1.0, no derivative yet
    assert pid.update_alpha(0.0) == pytest.approx(1.25)
    # e = 0.3: I = 0.4, P = 0.6, derivative max(0, -0.2) = 0
    assert pid.update_alpha(0.2) == pytest.approx(1.0)
    # e = 0.4: I = 0.6, P = 0.8, D = 0.1
    assert pid.update_alpha(0.1) == pytest.approx(1.5)
    # over the target: e = -0.5, I = 0.35, P = -1.0 -> clamped at 0
    assert pid.update_alpha(1.0) == 0.0
    assert pid.integral == pytest.approx(0.35)
    plain = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=0.5)
    integral_only = PIDLagrangianCallback(target_skip_ratio=0.5, kp=0.0, ki=0.5, kd=0.0)
    for measured in (0.1, 0.3, 0.9, 0.2):
        assert integral_only.update_alpha(measured) == pytest.approx(plain.update_alpha(measured))
    with pytest.raises(ValueError, match="kp must be a finite float >= 0"):
        PIDLagrangianCallback(0.5, kp=-1.0)


@pytest.mark.parametrize("pid", [False, True])
def test_lazy_ppo_passes_alpha_per_rollout_to_its_multiplier(pid):
    from sb3_lazyact import LazyPPO
    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback

    gains = dict(alpha_kp=1.0) if pid else dict(alpha_kp=0.0)
    model = LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, **gains)
    assert model.lagrangian_callback.per_rollout is True  # the default
    assert isinstance(model.lagrangian_callback, PIDLagrangianCallback) == pid
    model = LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, alpha_per_rollout=False, **gains)
    assert model.lagrangian_callback.per_rollout is False


def test_band_constraint_error_and_negative_alpha():
    callback = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=1.0, tolerance=0.05)
    assert callback.constraint_error(0.4) == pytest.approx(0.1)
    assert callback.constraint_error(0.52) == 0.0  # inside [0.5, 0.55]
    assert callback.constraint_error(0.75) == pytest.approx(-0.2)
    callback.update_alpha(0.75)
    assert callback.alpha == pytest.approx(-0.2)  # above the band: skipping costs reward
    assert (callback.alpha_lower, callback.alpha_upper) == (0.0, pytest.approx(-0.2))
    callback.update_alpha(0.53)
    # inside it the upper multiplier unwinds by the distance to the upper edge (0.02), the lower one stays at 0
    assert callback.alpha == pytest.approx(-0.18)
    callback.update_alpha(0.3)
    # under the target: the upper multiplier is released (0.25 > 0.18) and the lower one pushes (0.2)
    assert (callback.alpha_lower, callback.alpha_upper) == (pytest.approx(0.2), 0.0)
    callback.update_alpha(0.52)
    assert callback.alpha == pytest.approx(0.18)  # above the target the lower multiplier unwinds by 0.02
    # without a tolerance, the paper's one-sided rule (alpha >= 0)
    one_sided = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=1.0)
    one_sided.update_alpha(0.75)
    assert one_sided.alpha == 0.0
    # target 0 is unconstrained, with or without a tolerance
    unconstrained = LagrangianCallback(target_skip_ratio=0.0, alpha_lr=1.0, tolerance=0.05)
    unconstrained.update_alpha(0.8)
    assert unconstrained.alpha == 0.0


def test_band_in_the_pid_variant_and_the_loss():
    import torch as th

    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback
    from sb3_lazyact.common.losses import lagrangian_advantage

    pid = PIDLagrangianCallback(target_skip_ratio=0.5, kp=1.0, ki=0.5, tolerance=0.05)
    pid.update_alpha(0.75)
    assert pid.alpha == pytest.approx(-0.2 - 0.1)
    assert (pid.integral_lower, pid.integral_upper) == (0.0, pytest.approx(-0.1))
    # back inside the band: the proportional term of the upper edge is +0.02 and its integral -0.09
    pid.update_alpha(0.53)
    assert pid.alpha == pytest.approx(-0.07)
    # under the target: the upper controller is released at once, the lower one pushes (P 0.2 + I 0.1)
    pid.update_alpha(0.3)
    assert (pid.alpha_lower, pid.alpha_upper) == (pytest.approx(0.3), 0.0)
    reward, cost = th.tensor([1.0, -1.0]), th.tensor([2.0, 0.0])
    th.testing.assert_close(lagrangian_advantage(reward, cost, -0.5), (reward + 0.5 * cost) / 1.5)
    with pytest.raises(ValueError, match="skip_ratio_tolerance"):
        LagrangianCallback(target_skip_ratio=0.5, tolerance=-0.1)


@pytest.mark.parametrize("pid", [False, True])
def test_band_does_not_wind_up_below_the_target(pid):
    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback

    # A run that overshoots the band for a while and then falls back to the target: with one multiplier that held
    # still inside the band, the negative alpha it built up above the band stayed while the ratio crossed the band and
    # kept pushing it down under the target. Each edge's own multiplier is released as soon as its edge is not violated.
    if pid:
        callback = PIDLagrangianCallback(target_skip_ratio=0.5, kp=2.0, ki=2.0, tolerance=0.05)
    else:
        callback = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=2.0, tolerance=0.05)
    for measured in (0.75, 0.7, 0.7, 0.65):
        callback.update_alpha(measured)
    peak = callback.alpha
    assert peak < -0.5
    callback.update_alpha(0.52)  # back in the band, near its lower edge: the upper multiplier unwinds
    callback.update_alpha(0.5)
    assert peak < callback.alpha < 0.0 and callback.alpha_lower == 0.0
    # under the target the upper multiplier unwinds at the distance to the upper edge (0.1 a step, twice the lower
    # edge's 0.05 on which one multiplier would unwind), so after 6 adjustments nothing pushes the ratio down any
    # more (one multiplier that held still in the band would still be at -0.6 here) and the lower one pushes it up
    for _ in range(6):
        callback.update_alpha(0.45)
    assert callback.alpha_upper == 0.0 and callback.alpha > 0.0


def test_a_multiplier_saved_with_one_alpha_loads_with_it_split_by_sign():
    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback

    plain = LagrangianCallback(target_skip_ratio=0.5, alpha_lr=1.0, tolerance=0.05)
    state = {key: value for key, value in plain.__getstate__().items() if key not in ("alpha_lower", "alpha_upper")}
    plain.__setstate__({**state, "alpha": -0.3})
    assert (plain.alpha_lower, plain.alpha_upper, plain.alpha) == (0.0, -0.3, -0.3)
    pid = PIDLagrangianCallback(target_skip_ratio=0.5, kp=1.0, ki=1.0, tolerance=0.05)
    state = {
        key: value
        for key, value in pid.__getstate__().items()
        if key not in ("alpha_lower", "alpha_upper", "integral_lower", "integral_upper", "previous_upper_error")
    }
    pid.__setstate__({**state, "alpha": 0.7, "integral": 0.4})
    assert (pid.alpha, pid.integral_lower, pid.integral_upper, pid.previous_upper_error) == (0.7, 0.4, 0.0, None)


def test_deployed_measure_reads_the_deployed_skip_lengths():
    import torch as th

    from sb3_lazyact import LazyPPO

    callback = LagrangianCallback(target_skip_ratio=0.5, measure="deployed")
    callback.locals = {"deployed_skips": np.array([0, 3]), "infos": [{"lazyact": {"steps": 1}}, {"lazyact": {"steps": 1}}]}
    callback._on_step()
    assert (callback.window_decisions, callback.window_steps) == (2, 5)  # 3 / 5 skipped by the deployed policy
    sampled = LagrangianCallback(target_skip_ratio=0.5)
    sampled.locals = callback.locals
    sampled._on_step()
    assert (sampled.window_decisions, sampled.window_steps) == (2, 2)
    measures = r"\('sampled', 'deployed', 'evaluation', 'calibrated'\)"
    with pytest.raises(ValueError, match=rf"alpha_measure must be one of {measures}, got 'mode'"):
        LagrangianCallback(target_skip_ratio=0.5, measure="mode")
    # "evaluation" needs an algorithm that plays evaluation episodes for the multiplier: a check that lists only the
    # rollout measures refuses it
    from sb3_lazyact.common.lagrangian import check_skip_ratio_measure

    with pytest.raises(ValueError, match=r"one of \('sampled', 'deployed'\), got 'evaluation'.*LazyMAPPO"):
        check_skip_ratio_measure("evaluation")
    # in LazyPPO (the default measure): the maximum-entropy start at 0.8 has E[k] = 4, so the deployed policy
    # ("mean" rule) skips 4 of 5 states; with the mode rule its mode is k = 0 and it skips none
    for rule, steps_per_decision in (("mean", 5), ("mode", 1)):
        model = LazyPPO(
            "MlpPolicy",
            "CartPole-v1",
            max_skip=9,
            target_skip_ratio=0.8,
            n_steps=32,
            policy_kwargs=dict(deterministic_skip=rule),
        )
        th.manual_seed(0)
        model.learn(32)
        callback = model.lagrangian_callback
        assert callback.window_decisions > 0 and callback.window_steps == steps_per_decision * callback.window_decisions


def test_calibrated_measure_adds_the_running_offset_of_the_evaluations_to_the_deployed_window():
    from sb3_lazyact.common.lagrangian import OFFSET_EMA_WEIGHT

    callback = LagrangianCallback(target_skip_ratio=0.4, alpha_lr=1.0, measure="calibrated")
    callback.locals = {"deployed_skips": np.array([1, 1]), "infos": [{"lazyact": {"steps": 1}}, {"lazyact": {"steps": 1}}]}
    # before any evaluation: the deployed ratio of the window alone (an empty window measures no offset)
    callback.record_evaluation(decisions=1, primitive_steps=10)
    assert callback.measure_offset is None and callback.n_offset_measurements == 0
    callback._on_step()
    assert (callback.window_decisions, callback.window_steps) == (2, 4)  # deployed k = 1: SR 0.5
    assert callback.measured_skip_ratio == 0.5
    # evaluation episodes that skip 0.3 of their states: offset -0.2, and the adjustment acts on 0.5 - 0.2
    callback.record_evaluation(decisions=7, primitive_steps=10)
    assert callback.measure_offset == pytest.approx(-0.2)
    assert (callback.window_decisions, callback.window_steps) == (2, 4)  # the evaluation is not counted in
    assert callback.maybe_update(100)
    assert callback.last_skip_ratio == pytest.approx(0.3) and callback.alpha == pytest.approx(0.1)
    # the next evaluations: equal weights for the first ten, then an exponential moving average
    offsets, expected = [-0.2], -0.2
    for n in range(2, 15):
        callback._on_step()
        callback.record_evaluation(decisions=5, primitive_steps=10)  # SR 0.5 against the window's 0.5: sample 0
        offsets.append(0.0)
        expected = np.mean(offsets) if n <= 1 / OFFSET_EMA_WEIGHT else expected * (1 - OFFSET_EMA_WEIGHT)
        assert callback.measure_offset == pytest.approx(expected), n
        callback.maybe_update(100 * n)
    assert callback.n_offset_measurements == 14
    # clipped to [0, 1]
    callback.measure_offset = -0.9
    callback._on_step()
    assert callback.measured_skip_ratio == 0.0
    # the other measures ignore evaluations, "evaluation" counts them into its window
    deployed = LagrangianCallback(target_skip_ratio=0.4, measure="deployed")
    deployed.record([2])
    deployed.record_evaluation(decisions=7, primitive_steps=10)
    assert (deployed.window_decisions, deployed.window_steps, deployed.measure_offset) == (1, 2, None)
    evaluation = LagrangianCallback(target_skip_ratio=0.4, measure="evaluation")
    evaluation.record_evaluation(decisions=7, primitive_steps=10)
    assert (evaluation.window_decisions, evaluation.window_steps, evaluation.measure_offset) == (7, 10, None)
    # a multiplier saved before the calibrated measure existed loads without an offset
    state = {k: v for k, v in callback.__getstate__().items() if k not in ("measure_offset", "n_offset_measurements")}
    old = LagrangianCallback(target_skip_ratio=0.4)
    old.__setstate__(state)
    assert (old.measure_offset, old.n_offset_measurements) == (None, 0)


def _hand_built_lazy_env():
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_lazyact import LazyActWrapper

    return DummyVecEnv([lambda: LazyActWrapper(Monitor(gym.make("CartPole-v1")), max_skip=4)])


@pytest.mark.parametrize("measure", ["evaluation", "calibrated"])
def test_lazy_ppo_plays_the_deployed_policy_on_a_tenth_of_the_steps_for_the_evaluation_measures(measure):
    from sb3_lazyact import LazyPPO
    from sb3_lazyact.common.training import EVAL_STEP_FRACTION

    model = LazyPPO(
        "MlpPolicy", "CartPole-v1", max_skip=4, target_skip_ratio=0.5, alpha_measure=measure, n_steps=64, batch_size=64, seed=0
    )
    played = []
    original = model._play_deployed_episodes

    def counting(n_episodes, seed):
        result = original(n_episodes, seed)
        assert len(result["episode_lengths"]) == n_episodes and result["steps"] == sum(result["episode_lengths"])
        assert model.lagrangian_callback.measure == measure  # before the adjustment that closes the rollout
        played.append((model.num_timesteps, seed, n_episodes, sum(result["episode_lengths"])))
        return result

    model._play_deployed_episodes = counting
    model.learn(4000)
    callback = model.lagrangian_callback
    # nothing before the first train(); then as many whole episodes as a tenth of the steps trained holds
    assert played and played[0][0] > 0
    assert all(n_episodes >= 1 for _, _, n_episodes, _ in played)
    spent = sum(steps for *_, steps in played)
    assert spent <= EVAL_STEP_FRACTION * model.num_timesteps + max(steps / n for *_, n, steps in played)
    # the budget accrues at every check (also those that hold less than an episode) and pays for what was played
    assert played[-1][0] <= model._eval_budget_timesteps <= model.num_timesteps
    assert model._eval_step_budget == pytest.approx(EVAL_STEP_FRACTION * model._eval_budget_timesteps - spent)
    assert len({seed for _, seed, _, _ in played}) == len(played)  # seeded from seed and num_timesteps
    if measure == "calibrated":
        assert callback.n_offset_measurements == len(played) and callback.measure_offset is not None
    else:
        assert callback.measure_offset is None and callback.n_adjustments > 0


def test_the_evaluation_measures_need_an_env_that_can_be_copied():
    import gymnasium as gym

    from sb3_lazyact import LazyPPO

    with pytest.raises(ValueError, match=r"alpha_measure='calibrated' plays episodes.*DummyVecEnv.*alpha_eval_env="):
        LazyPPO("MlpPolicy", _hand_built_lazy_env(), max_skip=4, target_skip_ratio=0.5, alpha_measure="calibrated")
    # the deployed measure does not need one
    LazyPPO("MlpPolicy", _hand_built_lazy_env(), max_skip=4, target_skip_ratio=0.5)
    with pytest.raises(TypeError, match=r"alpha_eval_env must be an env id, a function .*got int"):
        LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, alpha_measure="calibrated", alpha_eval_env=3)
    with pytest.raises(ValueError, match=r"alpha_eval_episodes .*got 0"):
        LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, alpha_measure="calibrated", alpha_eval_episodes=0)
    # an env id or a function returning the raw env, for a VecEnv that does not say how to copy its env
    for source in ("CartPole-v1", lambda: gym.make("CartPole-v1")):
        model = LazyPPO(
            "MlpPolicy",
            _hand_built_lazy_env(),
            max_skip=4,
            target_skip_ratio=0.5,
            alpha_measure="calibrated",
            alpha_eval_env=source,
            alpha_eval_episodes=2,
            n_steps=64,
            batch_size=64,
        )
        model.learn(200)
        assert model.lagrangian_callback.n_offset_measurements >= 1


def test_make_lazy_vec_env_records_how_to_build_its_raw_env():
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecNormalize

    from sb3_lazyact import LazyActWrapper, make_lazy_vec_env
    from sb3_lazyact.common.env_util import evaluation_env_maker

    env = make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=3, frame_stack=2)
    maker = evaluation_env_maker(VecNormalize(env, norm_reward=False))  # through VecEnv wrappers
    assert maker is not None
    raw = maker(seed=5)
    assert raw.num_envs == 1 and raw.observation_space == env.observation_space  # the same wrappers (frame stack)
    assert raw.env_is_wrapped(Monitor) == [True] and raw.env_is_wrapped(LazyActWrapper) == [False]
    assert evaluation_env_maker(_hand_built_lazy_env()) is None


def test_the_calibrated_measure_survives_save_and_load(tmp_path):
    from sb3_lazyact import LazyPPO, make_lazy_vec_env

    model = LazyPPO(
        "MlpPolicy",
        make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=4),
        max_skip=4,
        target_skip_ratio=0.5,
        alpha_measure="calibrated",
        n_steps=64,
        batch_size=64,
        seed=1,
    )
    model.learn(1500)
    callback = model.lagrangian_callback
    saved = (callback.measure_offset, callback.n_offset_measurements, model._eval_step_budget, model._eval_episode_length)
    assert saved[1] >= 1
    model.save(tmp_path / "model.zip")
    loaded = LazyPPO.load(tmp_path / "model.zip", env=make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=4))
    restored = loaded.lagrangian_callback
    assert restored.measure == "calibrated"
    budget = (loaded._eval_step_budget, loaded._eval_episode_length)
    assert (restored.measure_offset, restored.n_offset_measurements, *budget) == saved
    loaded.learn(4000, reset_num_timesteps=False)
    assert loaded.lagrangian_callback.n_offset_measurements > saved[1]
    # the evaluation env is not saved (as the env is not): a model loaded onto an env that cannot be copied says so
    hand_built = LazyPPO.load(tmp_path / "model.zip", env=_hand_built_lazy_env())
    with pytest.raises(ValueError, match=r"alpha_eval_env="):
        hand_built.learn(100, reset_num_timesteps=False)
    # passed again to load, it is used
    given = LazyPPO.load(tmp_path / "model.zip", env=_hand_built_lazy_env(), alpha_eval_env="CartPole-v1")
    given.learn(4000, reset_num_timesteps=False)
    assert given.alpha_eval_env == "CartPole-v1" and given.lagrangian_callback.n_offset_measurements > saved[1]
