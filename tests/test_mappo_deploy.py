"""LazyMAPPO deployment: evaluate_lazy_policy on a ParallelEnv factory, decision grids and the ``grid`` CLI."""

import numpy as np
import pytest
import torch as th
from torch.utils.flop_counter import FlopCounterMode

from sb3_lazyact import evaluate_lazy_policy
from sb3_lazyact.__main__ import main
from sb3_lazyact.mappo import count_actor_flops, evaluate_lazy_mappo, plot_decision_grid
from tests.test_mappo import TargetMatchEnv, force_skip, make_model


def test_evaluate_lazy_policy_takes_a_lazy_mappo_and_a_parallel_env_factory():
    model = make_model(env_kwargs=dict(die_agent="agent_2", die_step=4, max_steps=9))
    force_skip(model, 2)
    actor_rows: list[int] = []
    model.policy.mlp_extractor.policy_net.register_forward_hook(
        lambda module, inputs, output: actor_rows.append(inputs[0].shape[0])
    )
    result = evaluate_lazy_policy(
        model, lambda: TargetMatchEnv(die_agent="agent_2", die_step=4, max_steps=9), n_eval_episodes=2
    )
    flops_rows = actor_rows.pop()  # the FLOPs count runs one row at the end
    assert flops_rows == 1
    # agents 0 and 1 decide at steps 0, 3, 6; agent 2 at 0 and 3 and dies at step 4
    assert result["inferences"] == sum(actor_rows) == 2 * (3 + 3 + 2)
    assert result["steps"] == result["agent_steps"] == 2 * (9 + 9 + 4)
    assert result["episodes"] == 2 and result["mean_length"] == 9
    assert result["skip_ratio"] == pytest.approx(1 - (3 + 3 + 2) / (9 + 9 + 4))
    assert "episode_rewards" not in result
    assert result["flops"] == result["flops_per_inference"] * result["inferences"]
    assert result["inference_seconds"] > 0 and result["acting_path"] == "actor" and result["quantized"] is False
    # the same keys as for a single-agent model
    single = evaluate_lazy_policy(make_cartpole_ppo(), "CartPole-v1", n_eval_episodes=1)
    assert set(single) <= set(result)


def make_cartpole_ppo():
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", "CartPole-v1", n_steps=64, seed=0)


def test_actor_flops_count_the_skip_and_action_heads_but_not_the_critic():
    model = make_model()
    obs_dim, hidden, n_skips, n_actions = 3, 64, 3, 3
    expected = 2 * (obs_dim * hidden + hidden * hidden + hidden * n_skips + (hidden + n_skips) * n_actions)
    assert count_actor_flops(model) == expected
    counter = FlopCounterMode(display=False)
    with th.no_grad(), counter:
        critic_space = model.policy.critic_observation_space
        model.policy.values({key: th.zeros((1, *critic_space[key].shape)) for key in critic_space})
    assert counter.get_total_flops() > 0  # the critic has FLOPs of its own, left out of the count above


def test_evaluate_lazy_policy_rejects_options_and_envs_that_do_not_apply_to_lazy_mappo():
    model = make_model()
    with pytest.raises(TypeError, match="function returning a new PettingZoo ParallelEnv"):
        evaluate_lazy_policy(model, "CartPole-v1")
    with pytest.raises(ValueError, match="not supported for LazyMAPPO"):
        evaluate_lazy_policy(model, TargetMatchEnv, quantize=True)


def test_decision_grids_mark_the_agents_that_ran_inference(tmp_path):
    model = make_model(env_kwargs=dict(die_agent="agent_2", die_step=4, max_steps=9))
    force_skip(model, 2)
    result = evaluate_lazy_mappo(
        model,
        lambda: TargetMatchEnv(die_agent="agent_2", die_step=4, max_steps=9),
        n_eval_episodes=1,
        return_decision_grids=True,
    )
    (grid,) = result["decision_grids"]
    expected = np.zeros((3, 9), dtype=bool)
    expected[:2, [0, 3, 6]] = True
    expected[2, [0, 3]] = True
    np.testing.assert_array_equal(grid, expected)
    assert grid.sum() == result["inferences"]
    path = plot_decision_grid(grid, tmp_path / "grid.png", agent_names=["a", "b", "c"])
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="agent_names has 2 names for a grid of 3 agents"):
        plot_decision_grid(grid, tmp_path / "bad.png", agent_names=["a", "b"])
    with pytest.raises(ValueError, match="non-empty 2-D array"):
        plot_decision_grid(np.zeros(5, dtype=bool), tmp_path / "bad.png")


def test_grid_command_writes_a_png_for_a_saved_simple_spread_model(tmp_path, capsys):
    from mpe2 import simple_spread_v3

    from sb3_lazyact import LazyMAPPO

    model = LazyMAPPO(
        "MlpPolicy",
        lambda: simple_spread_v3.parallel_env(N=3, max_cycles=10),
        n_envs=1,
        max_skip=2,
        n_steps=10,
        batch_size=16,
        seed=0,
    )
    model.learn(10)
    model.save(str(tmp_path / "model.pt"))
    output = tmp_path / "grid.png"
    argv = ["grid", str(tmp_path / "model.pt"), "--env", "simple_spread_v3", "--env-kwargs", "N:3", "max_cycles:10"]
    assert main([*argv, "--output", str(output)]) == 0
    report = capsys.readouterr().out
    assert "agent-steps (3 agents x 10 steps)" in report and str(output) in report
    assert output.read_bytes()[:4] == b"\x89PNG"
    # the wrong env (other observation size) and a missing file: clear errors, no traceback
    assert main(["grid", str(tmp_path / "model.pt"), "--env", "simple_spread_v3", "--env-kwargs", "N:5"]) == 2
    error = capsys.readouterr().err
    assert "env mismatch" in error and "obs_dim 18 (env: 30)" in error
    assert main(["grid", str(tmp_path / "missing.pt"), "--env", "simple_spread_v3"]) == 2
    assert "no such file" in capsys.readouterr().err
