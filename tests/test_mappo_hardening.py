"""Hardening of LazyMAPPO: load overrides, partial action masks, cost bootstrap, carried-over decisions,
the critic's skipping fraction, env_fn and load errors, constructor checks."""

import functools
import itertools
import math
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv

import sb3_lazyact.common.losses as losses_module
from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.lagrangian import LagrangianCallback, PIDLagrangianCallback
from sb3_lazyact.mappo import evaluate_lazy_mappo
from tests.test_mappo import GAMMA, TargetMatchEnv, force_skip, make_model


class ScriptedEnv(ParallelEnv):
    """
    Three agents observe ``[t / 10, onehot(t % 2)]`` and earn 1 for action 0. ``truncate_at`` maps agents to the step
    at which they alone are truncated (the others run to ``max_steps``). With ``mask_phase`` set, ``agent_0``'s
    info carries an action mask ruling out action 1 at the steps ``t`` with ``t % 2 == mask_phase`` and no mask
    at the other steps; ``agent_1`` and ``agent_2`` never get one.
    """

    metadata = {"name": "scripted_v0"}

    def __init__(self, max_steps: int = 100, truncate_at: dict[str, int] | None = None, mask_phase: int | None = None):
        self.possible_agents = ["agent_0", "agent_1", "agent_2"]
        self.agents: list[str] = []
        self.max_steps = max_steps
        self.truncate_at = truncate_at or {}
        self.mask_phase = mask_phase
        self.t = 0

    @functools.cache  # noqa: B019
    def observation_space(self, agent: str) -> spaces.Space:
        return spaces.Box(0.0, 10.0, shape=(3,), dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(3)

    def _obs(self) -> dict[str, np.ndarray]:
        return {agent: np.array([self.t / 10.0, self.t % 2 == 0, self.t % 2 == 1], dtype=np.float32) for agent in self.agents}

    def _infos(self) -> dict[str, dict]:
        infos: dict[str, dict] = {agent: {} for agent in self.agents}
        if self.mask_phase is not None and "agent_0" in infos and self.t % 2 == self.mask_phase:
            infos["agent_0"]["action_mask"] = np.array([1, 0, 1], dtype=np.int8)
        return infos

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.agents = list(self.possible_agents)
        self.t = 0
        return self._obs(), self._infos()

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        rewards = {agent: float(int(actions[agent]) == 0) for agent in self.agents}
        self.t += 1
        terminations = dict.fromkeys(self.agents, False)
        truncations = {agent: self.t >= self.truncate_at.get(agent, self.max_steps) for agent in self.agents}
        observations, infos = self._obs(), self._infos()
        self.agents = [agent for agent in self.agents if not truncations[agent]]
        return observations, rewards, terminations, truncations, infos


def multiplier_state(callback: LagrangianCallback) -> dict[str, Any]:
    # nan-safe comparison of the saved state (last_skip_ratio starts as nan)
    return {
        name: "nan" if isinstance(value, float) and math.isnan(value) else value
        for name, value in callback.__getstate__().items()
    }


def step_scale(callback: LagrangianCallback) -> float:
    # The factor of alpha_lr in the multiplier's last adjustment (1 for a multiplier without step scaling)
    return float(getattr(callback, "step_scale", 1.0))


# ---------------------------------------------------------------------------------------------------- 1. load overrides
def trained_model(**kwargs: Any) -> LazyMAPPO:
    params = dict(
        env_kwargs=dict(die_agent=None, max_steps=100),
        max_skip=2,
        target_skip_ratio=0.6,
        alpha_lr=1.0,
        alpha_kp=0.0,
        alpha_update_interval=1,
        # the paper's rule, whose interval bookkeeping the load tests check (per rollout, a rollout of fewer
        # gradient steps than the interval is adjusted once)
        alpha_per_rollout=False,
        # and the training decisions in its window
        alpha_measure="sampled",
    )
    params.update(kwargs)
    model = make_model(**params)
    force_skip(model, 0)
    model.learn(30)
    assert model.alpha > 0.0 and model.lagrangian_callback.n_adjustments >= 2
    return model


def env_fn() -> TargetMatchEnv:
    return TargetMatchEnv(die_agent=None, max_steps=100)


def test_load_without_overrides_keeps_the_multiplier_exactly(tmp_path):
    model = trained_model()
    # leave decisions in the measurement window, so that it is saved non-empty
    model.collect_rollouts()
    assert model.lagrangian_callback.window_decisions > 0
    model.save(str(tmp_path / "m.pt"))
    loaded = LazyMAPPO.load(str(tmp_path / "m.pt"), env_fn)
    assert type(loaded.lagrangian_callback) is LagrangianCallback
    assert multiplier_state(loaded.lagrangian_callback) == multiplier_state(model.lagrangian_callback)
    for name in ("n_envs", "n_steps", "batch_size", "learning_rate", "gamma", "max_skip", "cost_type", "policy_kwargs"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert [g["lr"] for g in loaded.policy.optimizer.param_groups] == [g["lr"] for g in model.policy.optimizer.param_groups]


def test_load_overrides_the_target_and_keeps_the_saved_multiplier_state(tmp_path):
    model = trained_model()
    model.save(str(tmp_path / "m.pt"))
    saved = model.lagrangian_callback
    loaded = LazyMAPPO.load(str(tmp_path / "m.pt"), env_fn, target_skip_ratio=0.3)
    callback = loaded.lagrangian_callback
    assert callback.target_skip_ratio == 0.3 and loaded.target_skip_ratio == 0.3
    # alpha, the counters and the measurement window are the saved ones
    assert callback.alpha == saved.alpha
    assert callback.n_adjustments == saved.n_adjustments
    assert (callback.window_decisions, callback.window_steps) == (saved.window_decisions, saved.window_steps)
    assert callback.update_interval == saved.update_interval and callback.alpha_lr == saved.alpha_lr
    # ... and training uses the new target: the ratio cost is 1 - (1 - 0.3) * n
    loaded.collect_rollouts()
    data = loaded.rollout_buffer.data
    np.testing.assert_allclose(data["costs"], 1.0 - 0.7 * data["primitive_steps"], rtol=1e-6)
    # the multiplier moves towards the new target: with SR = 0 each step is alpha_lr * (0.3 - 0)
    alpha, adjustments = callback.alpha, callback.n_adjustments
    loaded.train()
    assert callback.maybe_update(loaded._n_gradient_steps)
    assert callback.alpha > alpha
    assert callback.alpha == pytest.approx(alpha + 1.0 * step_scale(callback) * 0.3 * (callback.n_adjustments - adjustments))


def test_load_overrides_step_size_interval_gains_initial_alpha_and_learning_rate(tmp_path):
    # at constant rates (lr_decay=False): the default anneals every rate to 0 by the end of the call, whose factor
    # the loaded model keeps (test_mappo_pretraining.py), which would hide the new learning rate here
    model = trained_model(lr_decay=False)
    model.save(str(tmp_path / "m.pt"))
    saved = model.lagrangian_callback
    gradient_steps = model._n_gradient_steps
    loaded = LazyMAPPO.load(
        str(tmp_path / "m.pt"), env_fn, alpha_lr=0.25, alpha_update_interval=1000, learning_rate=2e-4, skip_lr_scale=3.0
    )
    callback = loaded.lagrangian_callback
    assert (callback.alpha_lr, callback.update_interval) == (0.25, 1000)
    assert callback.alpha == saved.alpha
    # the schedule is rebased on the new interval: no burst of adjustments, none until step 1000
    assert callback.n_adjustments == gradient_steps // 1000
    assert not callback.maybe_update(gradient_steps + 1)
    # the skip head at 3 times the new rate, times the decay factor of the saved call (1: a constant rate by default)
    assert [g["lr_scale"] for g in loaded.policy.optimizer.param_groups] == [1.0, 3.0]
    assert loaded.skip_lr_factor == model.skip_lr_factor and loaded.lr_factor == model.lr_factor == 1.0
    assert [g["lr"] for g in loaded.policy.optimizer.param_groups] == [2e-4, pytest.approx(6e-4 * model.skip_lr_factor)]
    # another interval: one adjustment at its next multiple (the saved count would mean none for a long time)
    loaded = LazyMAPPO.load(str(tmp_path / "m.pt"), env_fn, alpha_update_interval=2)
    callback = loaded.lagrangian_callback
    assert callback.n_adjustments == gradient_steps // 2
    callback.record([1])
    alpha = callback.alpha
    assert callback.maybe_update(gradient_steps + 2)
    assert callback.alpha > alpha
    assert callback.alpha == pytest.approx(alpha + 1.0 * step_scale(callback) * 0.6)
    # initial_alpha restarts the multiplier at that value
    loaded = LazyMAPPO.load(str(tmp_path / "m.pt"), env_fn, initial_alpha=0.125)
    assert loaded.alpha == 0.125 and loaded.lagrangian_callback.n_adjustments == saved.n_adjustments
    # gains: a plain multiplier loaded with alpha_kp becomes a PID whose integral carries the saved alpha
    loaded = LazyMAPPO.load(str(tmp_path / "m.pt"), env_fn, alpha_kp=2.0, alpha_kd=0.5)
    callback = loaded.lagrangian_callback
    assert isinstance(callback, PIDLagrangianCallback)
    assert (callback.kp, callback.kd, callback.alpha_lr) == (2.0, 0.5, saved.alpha_lr)
    assert callback.alpha == saved.alpha and callback.integral == saved.alpha and callback.previous_error is None


def test_load_overrides_the_gains_of_a_pid_multiplier(tmp_path):
    model = trained_model(alpha_kp=1.0)
    assert isinstance(model.lagrangian_callback, PIDLagrangianCallback)
    model.save(str(tmp_path / "pid.pt"))
    saved = model.lagrangian_callback
    loaded = LazyMAPPO.load(str(tmp_path / "pid.pt"), env_fn, alpha_kp=4.0, alpha_kd=1.0)
    callback = loaded.lagrangian_callback
    assert (callback.kp, callback.kd) == (4.0, 1.0)
    assert (callback.alpha, callback.integral, callback.previous_error) == (saved.alpha, saved.integral, saved.previous_error)


# ---------------------------------------------------------------------------------------------------- 1b. LazyPPO's rule
def test_the_constraint_defaults_are_lazy_ppo_s():
    from sb3_lazyact import LazyPPO

    model = make_model(target_skip_ratio=0.4)
    single = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, target_skip_ratio=0.4, n_steps=8, batch_size=8)
    mine, theirs = model.lagrangian_callback, single.lagrangian_callback
    assert type(mine) is type(theirs) is PIDLagrangianCallback
    for name in ("alpha_lr", "kp", "kd", "update_interval", "per_rollout", "tolerance"):
        assert getattr(mine, name) == getattr(theirs, name), name
    # the ratio measured: LazyMAPPO calibrates LazyPPO's with evaluation episodes (its agents' deterministic states
    # differ more)
    assert (mine.measure, theirs.measure) == ("calibrated", "deployed")
    assert model.lagrangian_scale == single.lagrangian_scale == "reward"
    assert model.policy.deterministic_skip == single.policy.deterministic_skip == "mean"
    # the skip head starts at the maximum-entropy pi_k whose skip ratio is the target
    with th.no_grad():
        probs = model.policy.distribution(th.as_tensor(np.eye(3, dtype=np.float32))).skip_distribution.distribution.probs
    mean_skip = (probs * th.arange(3)).sum(dim=1)
    th.testing.assert_close(mean_skip / (mean_skip + 1), th.full((3,), 0.4))


@pytest.mark.parametrize("measure", ["deployed", "sampled"])
def test_the_multiplier_measures_the_deployed_or_the_sampled_skip_lengths(measure):
    # pi_k = (0.6, 0, 0.4): the samples skip 0 or 2 states, the deployed rule ("mean", E[k] = 0.8) always 1
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=200), target_skip_ratio=0.4, alpha_measure=measure)
    with th.no_grad():
        model.policy.skip_net.weight.zero_()
        model.policy.skip_net.bias.copy_(th.log(th.tensor([0.6, 1e-9, 0.4])))
    model.collect_rollouts()
    callback = model.lagrangian_callback
    assert callback.window_decisions > 0
    if measure == "deployed":
        assert callback.window_steps == 2 * callback.window_decisions
    else:
        assert callback.window_steps != 2 * callback.window_decisions
        assert callback.window_steps == int(model.rollout_buffer.data["primitive_steps"].sum())


def test_the_evaluation_measure_counts_deployed_episodes_and_no_training_decision():
    # pi_k = (0.6, 0, 0.4): the samples skip 0 or 2 states, the deployed rule ("mean") always 1
    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=12), target_skip_ratio=0.4, alpha_measure="evaluation", alpha_eval_episodes=3
    )
    with th.no_grad():
        model.policy.skip_net.weight.zero_()
        model.policy.skip_net.bias.copy_(th.log(th.tensor([0.6, 1e-9, 0.4])))
    model.collect_rollouts()  # nothing trained yet: nothing to measure, and the rollout's decisions do not count
    callback = model.lagrangian_callback
    assert (callback.window_decisions, callback.window_steps) == (0, 0)
    model._measure_deployed_episodes()
    # 3 episodes x 3 agents x 12 steps, one decision per 2 steps
    assert (callback.window_decisions, callback.window_steps) == (54, 108)
    assert callback.window_skip_ratio == 0.5


def test_the_evaluation_measure_drives_every_adjustment(monkeypatch):
    import sb3_lazyact.mappo.evaluation as evaluation_module

    calls = []

    def fake_evaluation(model, env_fn, n_eval_episodes, seed, count_flops):
        calls.append((n_eval_episodes, seed))
        return {"inferences": 3, "agent_steps": 10, "steps": 10, "skip_ratio": 0.7, "mean_reward": 0.0}

    monkeypatch.setattr(evaluation_module, "evaluate_lazy_mappo", fake_evaluation)
    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=100),
        target_skip_ratio=0.4,
        alpha_measure="evaluation",
        alpha_eval_episodes=4,
        alpha_kp=0.0,
    )
    model.learn(40)  # 4 rollouts of 10 decisions (max_skip 2: at least 4 primitive steps each)
    callback = model.lagrangian_callback
    rollouts = model._n_updates
    # one evaluation per rollout after a train(), each the adjustment's whole measurement
    assert len(calls) == callback.n_adjustments == rollouts - 1 >= 1
    assert callback.last_skip_ratio == 0.7 and model.alpha < 0.0  # above the band: alpha went negative
    assert all(n == 4 for n, _ in calls) and len({seed for _, seed in calls}) == len(calls)


def test_the_calibrated_measure_corrects_the_training_states_deployed_ratio_by_the_evaluations(monkeypatch, tmp_path):
    import sb3_lazyact.mappo.evaluation as evaluation_module

    calls = []

    def fake_evaluation(model, env_fn, n_eval_episodes, seed, count_flops):
        calls.append(n_eval_episodes)
        # deployed episodes skip 0.2 of their states
        return dict(
            inferences=8, agent_steps=10, steps=10, skip_ratio=0.2, mean_reward=0.0, episode_lengths=[10], mean_length=10.0
        )

    monkeypatch.setattr(evaluation_module, "evaluate_lazy_mappo", fake_evaluation)
    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=100), target_skip_ratio=0.4, alpha_eval_episodes=1, alpha_kp=0.0
    )
    callback = model.lagrangian_callback
    assert callback.measure == "calibrated"
    # pi_k = (0.6, 0, 0.4): the samples skip 0 or 2 states, the deployed rule ("mean") always 1 (SR 0.5)
    with th.no_grad():
        model.policy.skip_net.weight.zero_()
        model.policy.skip_net.bias.copy_(th.log(th.tensor([0.6, 1e-9, 0.4])))
    model.collect_rollouts()  # the rollout's decisions count with their deployed skip length
    assert callback.window_decisions > 0 and callback.window_steps == 2 * callback.window_decisions
    model._n_gradient_steps += 1  # as after a train(): the next rollout evaluates the policy, then adjusts alpha
    model.collect_rollouts()
    assert calls == [1]
    assert callback.measure_offset == pytest.approx(0.2 - 0.5)
    assert callback.last_skip_ratio == pytest.approx(0.2) and model.alpha > 0.0  # below the target: alpha rises
    model.save(tmp_path / "model.zip")
    loaded = LazyMAPPO.load(tmp_path / "model.zip", env_fn)
    restored = loaded.lagrangian_callback
    saved = (restored.measure, restored.measure_offset, restored.n_offset_measurements)
    assert saved == ("calibrated", callback.measure_offset, 1)


def test_the_default_evaluation_budget_is_a_tenth_of_the_steps_trained(monkeypatch):
    import sb3_lazyact.mappo.evaluation as evaluation_module

    calls = []

    def fake_evaluation(model, env_fn, n_eval_episodes, seed, count_flops):
        calls.append((model.num_timesteps, n_eval_episodes))
        return {
            "inferences": 3 * n_eval_episodes,
            "agent_steps": 10 * n_eval_episodes,
            "steps": 10 * n_eval_episodes,
            "skip_ratio": 0.7,
            "mean_reward": 0.0,
            "episode_lengths": [5] * n_eval_episodes,
            "mean_length": 5.0,
        }

    monkeypatch.setattr(evaluation_module, "evaluate_lazy_mappo", fake_evaluation)
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), target_skip_ratio=0.4, alpha_measure="evaluation")
    assert model.alpha_eval_episodes is None
    model.learn(200)
    # the first check plays 1 episode; each later one as many 5-step episodes as 10 % of the steps trained allow
    assert calls[0][1] == 1
    budget = 0.1 * calls[0][0] - 5
    for (previous, _), (timesteps, n_episodes) in itertools.pairwise(calls):
        budget += 0.1 * (timesteps - previous)
        assert n_episodes == budget // 5
        budget -= 5 * n_episodes
    played = sum(5 * n for _, n in calls)
    assert abs(played - 0.1 * calls[-1][0]) <= 5 and len(calls) >= 3
    # a second learn() restarts num_timesteps: its steps fill the budget, they do not drain it
    calls.clear()
    model.learn(200)
    assert sum(5 * n for _, n in calls) >= 0.1 * 200 - 10


def test_the_evaluation_budget_is_saved_and_resumed(tmp_path):
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=12), target_skip_ratio=0.4, alpha_measure="evaluation")
    model.learn(400)
    assert model._eval_episode_length == 12.0 and model.lagrangian_callback.n_adjustments >= 2
    model.save(tmp_path / "model.zip")
    loaded = LazyMAPPO.load(tmp_path / "model.zip", lambda: TargetMatchEnv(die_agent=None, max_steps=12))
    state = ("_eval_step_budget", "_eval_budget_timesteps", "_eval_episode_length", "alpha_eval_episodes")
    assert [getattr(loaded, name) for name in state] == [getattr(model, name) for name in state]
    assert loaded.lagrangian_callback.measure == "evaluation"
    # a target of 0 has no constraint: no episode is played for it
    unconstrained = make_model(env_kwargs=dict(die_agent=None, max_steps=12), alpha_measure="evaluation")
    unconstrained.learn(60)
    assert unconstrained._eval_episode_length is None and unconstrained.alpha == 0.0


def test_a_file_saved_before_the_constraint_defaults_loads_with_its_own_settings(tmp_path, monkeypatch):
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), target_skip_ratio=0.4)
    model.save(str(tmp_path / "new.pt"))
    new = LazyMAPPO.load(str(tmp_path / "new.pt"), env_fn)
    assert (new.lagrangian_scale, new.policy.deterministic_skip) == ("reward", "mean")
    # an older file: no lagrangian_scale, no deterministic_skip in policy_kwargs, a one-sided plain multiplier
    model.lagrangian_callback = LagrangianCallback(0.4, alpha_lr=0.05)
    monkeypatch.setattr(model, "_excluded_save_params", lambda: [*LazyMAPPO._excluded_save_params(model), "lagrangian_scale"])
    model.save(str(tmp_path / "old.pt"))
    old = LazyMAPPO.load(str(tmp_path / "old.pt"), env_fn)
    assert (old.lagrangian_scale, old.policy.deterministic_skip) == ("none", "mode")
    callback = old.lagrangian_callback
    assert type(callback) is LagrangianCallback
    assert (callback.alpha_lr, callback.per_rollout, callback.tolerance, callback.measure) == (0.05, False, None, "sampled")


# ---------------------------------------------------------------------------------------------------- 2. partial masks
@pytest.mark.parametrize("mask_phase", [0, 1])
def test_masks_on_some_steps_only_are_stored_and_trained_as_acted(monkeypatch, mask_phase):
    # mask_phase 0: the first decision has a mask (the buffer used to fail with "inhomogeneous shape");
    # mask_phase 1: it has none (every mask used to be dropped, and training recomputed unmasked log-probs)
    model = LazyMAPPO(
        "MlpPolicy",
        lambda: ScriptedEnv(mask_phase=mask_phase),
        n_envs=2,
        max_skip=1,
        n_steps=8,
        batch_size=10_000,
        n_epochs=2,
        seed=0,
    )
    log_ratios: list[list[th.Tensor]] = []
    original = losses_module.clipped_surrogate_loss

    def recording_loss(terms, *args, **kwargs):
        log_ratios.append([log_ratio.detach().clone() for log_ratio, _ in terms])
        return original(terms, *args, **kwargs)

    # the shared loss (common/losses.py::lazy_ppo_loss) calls it
    monkeypatch.setattr(losses_module, "clipped_surrogate_loss", recording_loss)
    model.collect_rollouts()
    data = model.rollout_buffer.data
    masks = data["masks"]
    assert masks.shape == (len(data["rewards"]), 3)
    # rows acted without a mask (agents 1 and 2, and agent_0 at its unmasked steps) hold an all-true mask
    assert masks[data["agent_indices"] != 0].all()
    agent_0 = data["agent_indices"] == 0
    masked_start = data["start_times"] % 2 == mask_phase
    assert not masks[agent_0 & masked_start][:, 1].any() and masks[agent_0 & ~masked_start].all()
    assert (agent_0 & masked_start).any() and (agent_0 & ~masked_start).any()
    model.train()
    # at the first epoch's start the recomputed log-probs are the stored ones: ratio 1 before any update
    skip_log_ratio, action_log_ratio = log_ratios[0]
    th.testing.assert_close(skip_log_ratio, th.zeros_like(skip_log_ratio), atol=1e-5, rtol=0)
    th.testing.assert_close(action_log_ratio, th.zeros_like(action_log_ratio), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------------- 3. cost bootstrap
@pytest.mark.parametrize("cost_horizon", ["myopic", "discounted"])
def test_cost_of_a_decision_ended_by_truncation(cost_horizon):
    eps = 0.4
    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=4), n_steps=2, target_skip_ratio=eps, cost_horizon=cost_horizon
    )
    force_skip(model, 2)
    with th.no_grad():
        model.policy.cost_value_net.weight.zero_()
        model.policy.cost_value_net.bias.fill_(2.0)
    model.collect_rollouts()
    data = model.rollout_buffer.data
    # decisions at 0 (3 steps) and 3 (1 step, truncated at step 4)
    first, last = data["start_times"] == 0, data["start_times"] == 3
    assert data["dones"][last].all() and (data["primitive_steps"][last] == 1).all() and last.sum() == 3
    np.testing.assert_allclose(data["costs"][first], 1.0 - (1.0 - eps) * 3, rtol=1e-6)
    own_cost = 1.0 - (1.0 - eps) * 1
    if cost_horizon == "myopic":
        # the decision's own cost, exactly: a myopic cost critic has nothing to bootstrap
        assert (data["costs"][last] == np.float32(own_cost)).all()
    else:
        np.testing.assert_allclose(data["costs"][last], own_cost + GAMMA * 2.0, rtol=1e-6)


# ---------------------------------------------------------------------------------------------------- 4. carried decisions
def decision_rows(model: LazyMAPPO) -> list[tuple]:
    data = model.rollout_buffer.data
    return [
        (
            int(data["env_indices"][row]),
            int(data["agent_indices"][row]),
            int(data["start_times"][row]),
            int(data["primitive_steps"][row]),
            tuple(data["actions"][row].tolist()),
            round(float(data["skip_log_probs"][row]), 5),
            round(float(data["rewards"][row]), 5),
        )
        for row in range(len(data["rewards"]))
    ]


def test_pending_decisions_carry_over_to_the_next_rollout():
    def build(n_steps: int) -> LazyMAPPO:
        # every agent plans 3 steps: 6 decisions at steps 0, 3, 6, ...; a rollout of 2 decisions per agent ends
        # after step 3 with the decisions made there in flight
        model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), n_envs=2, max_skip=5, n_steps=n_steps)
        force_skip(model, 2)
        return model

    uninterrupted = build(4)
    uninterrupted.collect_rollouts()
    split = build(2)
    split.collect_rollouts()
    first_rows = decision_rows(split)
    pending = {
        (env_idx, split.env.agent_index[agent]): decision
        for env_idx in range(2)
        for agent, decision in split._pending[env_idx].items()
    }
    # decisions in flight at the rollout's end are not cut ...
    assert pending
    # ... and each live stream bootstraps with its next decision's start values: the pending decision's stored ones
    for key, decision in pending.items():
        assert split.rollout_buffer.last_values[key] == (decision.value, decision.cost_value)
    split.collect_rollouts()
    second_rows = decision_rows(split)
    # a carried decision is recorded in the rollout where it finishes, with the values it was made with
    data = split.rollout_buffer.data
    for (env_idx, agent_idx), decision in pending.items():
        row = np.flatnonzero(
            (data["env_indices"] == env_idx)
            & (data["agent_indices"] == agent_idx)
            & (data["start_times"] == decision.start_time)
        )
        assert len(row) == 1 and data["values"][row[0]] == np.float32(decision.value)
    # the same decisions as one uninterrupted rollout of the same length and seed
    assert split.num_decisions == uninterrupted.num_decisions
    assert sorted(first_rows + second_rows) == sorted(decision_rows(uninterrupted))
    # no decision is recorded with fewer steps than it planned (no episode ended here)
    for rows in (first_rows, second_rows):
        assert all(steps == round(action[0]) + 1 for _, _, _, steps, action, _, _ in rows)


def test_training_across_rollouts_with_carried_decisions():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=30), n_envs=2, max_skip=5, n_steps=2, n_epochs=2)
    model.learn(4 * 2 * 4)
    assert model._n_updates >= 4 and model._n_updates % 2 == 0
    data = model.rollout_buffer.data
    assert np.isfinite(data["advantages"]).all() and np.isfinite(data["returns"]).all()
    # a decision carried over starts before the rollout that records it
    assert (data["start_times"] < model._env_time[0] - 4).any()


# ---------------------------------------------------------------------------------------------------- 5. skipping fraction
def test_skipping_fraction_is_one_definition_at_decisions_truncations_and_rollout_ends():
    # possible agents 3; fraction column of the critic rows: obs (3) + fallback state (3 x 3) -> index 12
    model = LazyMAPPO(
        "MlpPolicy",
        lambda: ScriptedEnv(truncate_at={"agent_0": 5}),
        n_envs=1,
        max_skip=2,
        n_steps=10,
        batch_size=8,
        gamma=GAMMA,
        seed=0,
    )
    force_skip(model, 0)
    critic_fractions: list[list[float]] = []
    original = model._critic_values

    def recording(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        critic_fractions.append([round(float(fraction), 6) for fraction in rows["skipping"][:, 0]])
        return original(rows)

    model._critic_values = recording  # type: ignore[method-assign]
    model._reset_all()

    def decide(planned: dict[str, int]) -> dict[str, float]:
        before = set(model._pending[0])
        model._decide()
        new = {agent: model._pending[0][agent] for agent in model._pending[0] if agent not in before}
        assert set(new) == set(planned)
        for agent, steps in planned.items():
            new[agent].planned_steps = steps
        return {agent: round(float(decision.critic_observation["skipping"][0]), 6) for agent, decision in new.items()}

    # t=0: nobody is busy
    assert decide({"agent_0": 3, "agent_1": 1, "agent_2": 2}) == dict.fromkeys(("agent_0", "agent_1", "agent_2"), 0.0)
    model._step_envs()
    # t=1: agent_1's queue ran out; agent_0 and agent_2 still skip
    assert decide({"agent_1": 1}) == {"agent_1": round(2 / 3, 6)}
    model._step_envs()
    # t=2: agent_1 and agent_2 ran out; agent_0 still skips
    assert decide({"agent_1": 3, "agent_2": 1}) == {"agent_1": round(1 / 3, 6), "agent_2": round(1 / 3, 6)}
    model._step_envs()
    # t=3: agent_0 and agent_2 ran out; agent_1 (planned 3 from t=2) still skips
    assert decide({"agent_0": 1, "agent_2": 3}) == {"agent_0": round(1 / 3, 6), "agent_2": round(1 / 3, 6)}
    model._step_envs()
    # t=4, rollout's end: agent_1 and agent_2 are in flight (their stored values bootstrap their streams); agent_0's
    # queue ran out: V of its state, with 2 of 3 agents skipping (not 0, not counting agent_0)
    critic_fractions.clear()
    model._flush()
    assert critic_fractions == [[round(2 / 3, 6)]]
    assert set(model._pending[0]) == {"agent_1", "agent_2"}
    # t=4: agent_0 decides with the same fraction
    assert decide({"agent_0": 1}) == {"agent_0": round(2 / 3, 6)}
    critic_fractions.clear()
    model._step_envs()
    # t=5: agent_0 is truncated alone; agent_1 ran its 3 steps; agent_2 (t=3, 3 steps) still skips: the truncation
    # bootstrap row sees 1 of 3
    assert critic_fractions == [[round(1 / 3, 6)]]
    assert set(model._pending[0]) == {"agent_2"}


# ---------------------------------------------------------------------------------------------------- 6. env_fn
def test_an_env_instance_for_env_fn_is_refused_with_a_clear_error():
    from mpe2 import simple_spread_v3

    env = simple_spread_v3.parallel_env(N=2, max_cycles=5)
    with pytest.raises(TypeError, match=r"env_fn must be a function .*aec_to_parallel_wrapper.*lambda: simple_spread_v3"):
        LazyMAPPO("MlpPolicy", env, n_envs=1)
    with pytest.raises(TypeError, match=r"env_fn must be a function .*got int"):
        LazyMAPPO("MlpPolicy", 3, n_envs=1)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match=r"env_fn\(\) returned str.*new ParallelEnv"):
        LazyMAPPO("MlpPolicy", lambda: "not an env", n_envs=1)
    model = make_model()
    with pytest.raises(TypeError, match=r"env_fn must be a function .*TargetMatchEnv"):
        evaluate_lazy_mappo(model, TargetMatchEnv())  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------- 7. load errors
def test_load_refuses_files_that_are_not_lazy_mappo_models(tmp_path):
    from stable_baselines3 import PPO

    missing = tmp_path / "missing.pt"
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        LazyMAPPO.load(str(missing), env_fn)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00\x01 this is not a model \xff" * 10)
    with pytest.raises(ValueError, match=r"garbage\.pt.* is not a LazyMAPPO file"):
        LazyMAPPO.load(str(garbage), env_fn)
    # an SB3 zip, as LazyPPO.save writes it
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(str(tmp_path / "ppo.zip"))
    with pytest.raises(ValueError, match=r"ppo\.zip.* is not a LazyMAPPO file.*SB3 model.*LazyPPO\.load"):
        LazyMAPPO.load(str(tmp_path / "ppo.zip"), env_fn)
    th.save({"policy": {}, "weights": [1, 2]}, str(tmp_path / "dict.pt"))
    with pytest.raises(ValueError, match=r"dict\.pt.* is not a LazyMAPPO file: it holds a dict with the keys \['policy'"):
        LazyMAPPO.load(str(tmp_path / "dict.pt"), env_fn)
    # a file LazyMAPPO wrote before it was an SB3 algorithm (a torch.save dict)
    old = dict.fromkeys(("policy_class", "init_kwargs", "policy", "optimizer", "lagrangian", "num_timesteps"), 0)
    th.save(old, str(tmp_path / "old.pt"))
    with pytest.raises(ValueError, match=r"old\.pt.* was saved by LazyMAPPO before it became an SB3 algorithm"):
        LazyMAPPO.load(str(tmp_path / "old.pt"), env_fn)
    th.save([1, 2, 3], str(tmp_path / "list.pt"))
    with pytest.raises(ValueError, match=r"list\.pt.* is not a LazyMAPPO file: it holds a list"):
        LazyMAPPO.load(str(tmp_path / "list.pt"), env_fn)
    # a LazyMAPPO model (an SB3 zip) loads, whatever its suffix
    model = make_model()
    model.save(str(tmp_path / "model.zip"))
    assert LazyMAPPO.load(str(tmp_path / "model.zip"), env_fn).max_skip == model.max_skip


# ---------------------------------------------------------------------------------------------------- 8. constructor checks
def env_fn_that_must_not_run() -> ParallelEnv:
    raise AssertionError("an env was built before the arguments were checked")


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("n_epochs", 0),
        ("n_epochs", -1),
        ("n_epochs", 2.0),
        ("n_envs", 0),
        ("learning_rate", -1e-3),
        ("learning_rate", float("inf")),
        ("learning_rate", float("nan")),
        ("clip_range", 0.0),
        ("clip_range", float("inf")),
        ("ent_coef", -0.01),
        ("ent_coef", float("nan")),
        ("skip_ent_coef", float("nan")),
        ("skip_ent_coef", float("inf")),
        ("vf_coef", float("inf")),
        ("vf_coef", -0.5),
        ("cost_vf_coef", -0.5),
        ("max_grad_norm", 0.0),
        ("max_grad_norm", float("inf")),
        ("gae_lambda", -0.1),
        ("gae_lambda", 1.5),
        ("gae_lambda", float("nan")),
    ],
)
def test_bad_constructor_arguments_are_refused_before_any_env_is_built(name, value):
    with pytest.raises(ValueError, match=rf"^{name} must be .*got {value!r}"):
        LazyMAPPO("MlpPolicy", env_fn_that_must_not_run, **{name: value})


class NonFiniteEnv(ScriptedEnv):
    """ScriptedEnv whose observation (or reward) of ``agent_1`` turns NaN / inf at step 3."""

    def __init__(self, what: str) -> None:
        super().__init__(max_steps=20)
        self.what = what

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        observations, rewards, terminations, truncations, infos = super().step(actions)
        if self.t >= 3:
            if self.what == "observation":
                observations["agent_1"] = np.full(3, np.nan, dtype=np.float32)
            else:
                rewards["agent_1"] = float("inf")
        return observations, rewards, terminations, truncations, infos


@pytest.mark.parametrize("what", ["observation", "reward"])
def test_non_finite_observations_or_rewards_stop_training_with_a_clear_error(what):
    model = LazyMAPPO("MlpPolicy", lambda: NonFiniteEnv(what), n_envs=1, max_skip=1, n_steps=10, batch_size=8, seed=0)
    with pytest.raises(ValueError, match=rf"non-finite {what} \(NaN or inf\) near primitive step"):
        model.learn(10)
