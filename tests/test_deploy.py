from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from torch import nn
from torch.ao.nn.quantized.dynamic import Linear as DynamicQuantizedLinear

from sb3_lazyact import (
    DeterministicLazyActor,
    LazyPPO,
    LazyRunner,
    MinAtarCNN,
    count_inference_flops,
    evaluate_lazy_policy,
    export_lazy_actor,
    make_lazy_vec_env,
    quantize_acting_policy,
)
from sb3_lazyact.common.deploy import DeterministicActor, build_lazy_actor
from tests.envs import ImageEnv, TargetEnv


class DiscreteObsEnv(gym.Env):
    """Discrete(5) observations, MultiDiscrete([3, 2]) actions, 10-step episodes."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Discrete(5)
        self.action_space = spaces.MultiDiscrete([3, 2])
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.t = 0
        return int(self.np_random.integers(5)), {}

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict]:
        self.t += 1
        return int(self.np_random.integers(5)), float(action[0] == 2), False, self.t >= 10, {}


def sharpen(policy: nn.Module, factor: float = 50.0) -> None:
    """Scale the (barely trained) heads so that argmax margins are far above float rounding."""
    with th.no_grad():
        for head in (policy.skip_net, policy.action_net):
            head.weight.mul_(factor)
            head.bias.mul_(factor)


def tiny_lazy(env_id: Any, policy: str = "MlpPolicy", **kwargs: Any) -> LazyPPO:
    # SB3's orthogonal skip init (initial_no_skip_prob=None): a skip head whose mode varies with the state
    # and the mode rule, so that the skip lengths of a batch differ (see test_deterministic_skip for the other rules)
    policy_kwargs = dict(initial_no_skip_prob=None, deterministic_skip="mode", **kwargs.pop("policy_kwargs", {}))
    model = LazyPPO(policy, env_id, max_skip=4, n_steps=16, batch_size=16, seed=0, policy_kwargs=policy_kwargs, **kwargs)
    sharpen(model.policy)
    return model


def minatar_breakout() -> gym.Env:
    pytest.importorskip("minatar")
    from minatar.gym import register_envs

    if "MinAtar/Breakout-v1" not in gym.registry:
        register_envs()
    return gym.make("MinAtar/Breakout-v1")


def sample_obs(space: spaces.Space, n: int = 64, seed: int = 0) -> np.ndarray:
    space.seed(seed)
    return np.stack([np.asarray(space.sample()) for _ in range(n)])


def run_exported(path: Any, fmt: str, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if fmt == "onnx":
        import onnxruntime

        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        skips, actions = session.run(None, {"obs": obs})
        return skips, actions
    module = th.jit.load(str(path))
    skips, actions = module(th.as_tensor(obs))
    return skips.numpy(), actions.numpy()


CASES = {
    "discrete-mlp": lambda: (tiny_lazy("CartPole-v1"), None),
    "box-mlp": lambda: (tiny_lazy("Pendulum-v1"), None),
    "image-cnn": lambda: (
        tiny_lazy(ImageEnv(), "CnnPolicy", policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=32))),
        ImageEnv(),
    ),
    "minatar-cnn": lambda: (
        tiny_lazy(minatar_breakout(), policy_kwargs=dict(features_extractor_class=MinAtarCNN, net_arch=[])),
        minatar_breakout(),
    ),
}


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_exported_actor_matches_predict(case, fmt, tmp_path):
    model, raw_env = CASES[case]()
    # raw env observations: channel-last images for the CNN cases (SB3 transposes uint8 images for training)
    transpose = case == "image-cnn"
    obs = sample_obs(raw_env.observation_space if raw_env is not None else model.observation_space)
    expected, _ = model.predict(obs, deterministic=True)
    path = export_lazy_actor(model, tmp_path / f"actor.{fmt}", format=fmt, transpose_image=transpose)
    assert path.is_file()
    skips, actions = run_exported(path, fmt, obs)
    assert skips.dtype == np.int64 and skips.shape == (len(obs),)
    np.testing.assert_array_equal(skips, expected[:, 0])
    assert len(np.unique(skips)) > 1  # the batch exercises several skip lengths
    if isinstance(model.policy.inner_action_space, spaces.Box):
        assert actions.dtype == np.float32
        np.testing.assert_allclose(actions, expected[:, 1:], rtol=0, atol=1e-5)
    else:
        assert actions.dtype == np.int64 and actions.shape == (len(obs),)
        np.testing.assert_array_equal(actions, expected[:, 1])
    # the exported actor does not alter the model
    again, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(again, expected)


def test_image_actor_in_the_policy_layout(tmp_path):
    model = tiny_lazy(ImageEnv(), "CnnPolicy", policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=32)))
    assert model.observation_space.shape == (1, 36, 36)  # SB3 transposed it
    obs = sample_obs(model.observation_space)
    expected, _ = model.predict(obs, deterministic=True)
    skips, actions = run_exported(export_lazy_actor(model, tmp_path / "actor.pt", format="torchscript"), "torchscript", obs)
    np.testing.assert_array_equal(np.stack([skips, actions], axis=1), expected)


@pytest.mark.parametrize("env_factory", [DiscreteObsEnv, lambda: gym.make("CartPole-v1")])
@pytest.mark.parametrize("condition_action_on_skip", [True, False])
def test_actor_module_matches_predict_on_other_spaces(env_factory, condition_action_on_skip):
    # Discrete observations (one-hot inside the module), MultiDiscrete inner actions, unconditioned action head
    model = tiny_lazy(env_factory(), policy_kwargs=dict(condition_action_on_skip=condition_action_on_skip))
    obs = sample_obs(model.observation_space)
    expected, _ = model.predict(obs, deterministic=True)
    actor = build_lazy_actor(model)
    skips, actions = actor(th.as_tensor(obs))
    flat = np.concatenate([skips.numpy()[:, None], actions.numpy().reshape(len(obs), -1)], axis=1)
    np.testing.assert_array_equal(flat, expected)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_plain_actor_matches_ppo_predict(env_id):
    ppo = PPO("MlpPolicy", env_id, n_steps=16, batch_size=16, seed=0)
    with th.no_grad():
        ppo.policy.action_net.weight.mul_(50)
    obs = sample_obs(ppo.observation_space)
    expected, _ = ppo.predict(obs, deterministic=True)
    with th.no_grad():
        actions = DeterministicActor(ppo.policy)(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(actions, expected, rtol=0, atol=0)


@pytest.mark.parametrize("n_envs", [1, 3])
def test_runner_actor_module_and_predict_path_agree(n_envs):
    model = tiny_lazy("CartPole-v1")
    skip_rows = []
    model.policy.skip_net.register_forward_hook(lambda module, inputs, output: skip_rows.append(inputs[0].shape[0]))
    results = {}
    for use_actor_module in (True, False):
        env = make_lazy_vec_env("CartPole-v1", n_envs=n_envs, max_skip=4, seed=3, lazy_wrapper=False)
        results[use_actor_module] = evaluate_lazy_policy(
            model, env, n_eval_episodes=4, return_episode_rewards=True, use_actor_module=use_actor_module
        )
    fast, sb3 = results[True], results[False]
    assert fast["acting_path"] == "actor_module" and sb3["acting_path"] == "predict"
    for key in ("episode_rewards", "episode_lengths", "inferences", "forward_calls", "steps", "skip_ratio"):
        assert fast[key] == sb3[key], key
    # the module shares the policy's layers: the skip head ran once per decision state on both paths (with several
    # envs also for the extra and unfinished episodes, which the result does not count)
    rows = sum(skip_rows[: fast["forward_calls"]])
    assert rows == fast["inferences"] if n_envs == 1 else rows >= fast["inferences"]
    assert 0 < fast["inferences"] < fast["steps"]


def test_quantized_copy_mostly_agrees_with_trained_model():
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=4,
        n_steps=64,
        batch_size=64,
        seed=0,
        policy_kwargs=dict(initial_no_skip_prob=None, deterministic_skip="mode"),  # a skip head spread over k
    ).learn(2000)
    quantized = quantize_acting_policy(model)
    assert isinstance(quantized.skip_net, DynamicQuantizedLinear) and isinstance(quantized.action_net, DynamicQuantizedLinear)
    assert not any(isinstance(m, nn.Linear) for m in quantized.modules())  # every Linear layer is quantised
    assert isinstance(model.policy.skip_net, nn.Linear)  # the model keeps its float layers
    rng = np.random.default_rng(0)
    obs = (rng.standard_normal((256, 4)) * [1.0, 1.0, 0.1, 1.0]).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    assert len(np.unique(expected[:, 0])) > 1
    got, _ = quantized.predict(obs, deterministic=True)
    agreement = float(np.mean(np.all(got == expected, axis=1)))
    assert agreement >= 0.9, agreement
    # the deterministic actor module on the quantised copy gives the quantised copy's own decisions
    skips, actions = DeterministicLazyActor(quantized)(th.as_tensor(obs))
    np.testing.assert_array_equal(np.stack([skips.numpy(), actions.numpy()], axis=1), got)


def test_evaluate_with_quantize_acts_with_the_int8_copy():
    model = tiny_lazy(TargetEnv())
    called = []
    model.policy.skip_net.register_forward_hook(lambda module, inputs, output: called.append(inputs[0].shape[0]))
    result = evaluate_lazy_policy(model, TargetEnv(), n_eval_episodes=2, quantize=True)
    assert result["quantized"] and result["forward_calls"] > 0 and result["inferences"] > 0
    assert called == [1]  # decisions ran the int8 copy; only the FLOPs count ran the float network, once
    assert result["flops_per_inference"] == count_inference_flops(model)
    assert result["flops"] == result["flops_per_inference"] * result["inferences"]
    # a PPO straight after training (its distribution object holds non-leaf tensors, which deepcopy refuses)
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, n_epochs=1, seed=0).learn(16)
    plain = evaluate_lazy_policy(ppo, make_vec_env("CartPole-v1", seed=1), n_eval_episodes=2, quantize=True)
    assert plain["inferences"] == plain["steps"] and plain["quantized"]


def test_deploy_bad_inputs(tmp_path):
    model = tiny_lazy("CartPole-v1")
    with pytest.raises(ValueError, match=r"format must be one of \('onnx', 'torchscript'\), got 'tflite'"):
        export_lazy_actor(model, tmp_path / "a", format="tflite")
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16)
    with pytest.raises(TypeError, match="must be a LazyPPO model or a LazyActorCriticPolicy, got PPO"):
        export_lazy_actor(ppo, tmp_path / "a.onnx")
    cartpole = gym.make("CartPole-v1")
    dict_space = spaces.Dict({"state": cartpole.observation_space})
    dict_env = gym.wrappers.TransformObservation(cartpole, lambda obs: {"state": obs}, observation_space=dict_space)
    dict_model = LazyPPO("MultiInputPolicy", dict_env, max_skip=2, n_steps=16, batch_size=16)
    with pytest.raises(ValueError, match=r"export supports Box .* observation spaces, got observation_space=Dict"):
        export_lazy_actor(dict_model, tmp_path / "a.onnx")
    with pytest.raises(ValueError, match="transpose_image=True needs a channel-first image observation space"):
        export_lazy_actor(model, tmp_path / "a.onnx", transpose_image=True)
    with pytest.raises(ValueError, match="dtype must be one of"):
        quantize_acting_policy(model, dtype=th.int8)
    with pytest.raises(ValueError, match="pass one or the other, got both"):
        evaluate_lazy_policy(model, gym.make("CartPole-v1"), acting_policy=quantize_acting_policy(model), quantize=True)
    with pytest.raises(ValueError, match="acting_policy must be of the same kind"):
        LazyRunner(model, acting_policy=ppo.policy)
    # a Dict-observation model still runs in the runner, through SB3's predict path
    runner = LazyRunner(dict_model)
    assert runner.acting_path == "predict"


def test_minatar_cnn():
    space = spaces.Box(0.0, 1.0, shape=(10, 10, 4), dtype=bool)
    extractor = MinAtarCNN(space, features_dim=32)
    features = extractor(th.as_tensor(sample_obs(space, n=5)).float())
    assert features.shape == (5, 32) and (features >= 0).all()
    # channel-first layout gives the same features when the input is transposed
    first = MinAtarCNN(spaces.Box(0.0, 1.0, shape=(4, 10, 10)), features_dim=32, channels_last=False)
    first.load_state_dict(extractor.state_dict())
    obs = th.as_tensor(sample_obs(space, n=5)).float()
    th.testing.assert_close(first(obs.permute(0, 3, 1, 2)), extractor(obs))
    with pytest.raises(ValueError, match="needs a 3-d Box observation space"):
        MinAtarCNN(spaces.Box(0, 1, shape=(10,)))
    with pytest.raises(ValueError, match="features_dim must be an int >= 1, got 0"):
        MinAtarCNN(space, features_dim=0)
    with pytest.raises(ValueError, match="at least 3 x 3 pixels"):
        MinAtarCNN(spaces.Box(0, 1, shape=(2, 10, 4)))
