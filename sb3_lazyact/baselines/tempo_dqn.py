"""TempoDQN: the TempoRL baseline (Biedenkapp, Rajan, Hutter, Lindauer, ICML 2021) on SB3's DQN."""

from copy import deepcopy
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_lazyact.baselines.buffers import SkipReplayBuffer, SkipReplayBufferSamples
from sb3_lazyact.baselines.policies import (
    CnnPolicy,
    MlpPolicy,
    SkipQNetwork,
    TempoDQNPolicy,
    check_discrete_action_space,
    check_skip_dim,
)
from sb3_lazyact.common.wrappers import LazyActWrapper

SelfTempoDQN = TypeVar("SelfTempoDQN", bound="TempoDQN")


class _SkipStart:
    """A start state inside the current repeat, with its running discounted reward sum."""

    __slots__ = ("discount", "n_steps", "obs", "reward")

    def __init__(self, obs: np.ndarray) -> None:
        self.obs = obs
        self.reward = 0.0
        self.discount = 1.0
        self.n_steps = 0


class TempoDQN(DQN):
    """
    TempoRL's DQN (Biedenkapp, Rajan, Hutter, Lindauer, "TempoRL: Learning When to Act", ICML 2021).

    At a decision state the behaviour Q-network picks the action ``a`` (epsilon-greedy) and the skip Q-network
    ``Q(s, a, j)``, conditioned on that action, picks the skip length ``j in {0, ..., skip_dim - 1}``
    (epsilon-greedy with the same epsilon); ``a`` is then executed ``j + 1`` times, fewer if the episode
    terminates or is truncated. The algorithm trains on the raw env and executes the repeats itself, primitive
    step by primitive step, so it sees every intermediate state:

    - every primitive transition goes into SB3's replay buffer; the behaviour Q learns from it with the
      standard (one-step) DQN target;
    - after each primitive step, every start state visited inside the current repeat gets a skip-connection
      transition ``(s_start, a, j = n - 1, s', sum_{i<n} gamma^i r_i, d)`` in a :class:`SkipReplayBuffer`
      (``n`` primitive steps from that start; a repeat of length ``m`` gives ``m (m + 1) / 2`` of them); the skip
      Q learns from them with the target ``R + (1 - d) gamma^n Q_target(s', argmax_a Q(s', a))``.

    Units: ``total_timesteps`` (``learn``), ``num_timesteps``, ``learning_starts``, ``train_freq`` and
    ``target_update_interval`` count primitive steps, as in DQN. ``num_decisions`` counts decisions (points where
    a new ``(a, j)`` was chosen; after ``learning_starts`` each one runs both Q-networks once). Logged as
    ``lazyact/decisions`` and ``lazyact/skip_ratio`` (skipped primitive steps over primitive steps, since the
    previous log dump).

    ``predict`` (and the policy's ``_predict``) returns the flat composite action ``[j, a]``, the action format of
    ``LazyActWrapper(env, max_skip=skip_dim - 1)``; deploy on the raw env with
    :func:`sb3_lazyact.evaluate_lazy_policy`, which counts inferences and FLOPs as for LazyPPO.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, or a :class:`TempoDQNPolicy` subclass)
    :param env: The raw environment (not LazyAct-wrapped) with a ``Discrete`` action space; an id is made
    :param skip_dim: J, the number of skip lengths (the action is repeated 1 to J times; TempoRL's Atari runs:
        10). 1 is plain DQN with an extra skip network that always picks j = 0
    :param skip_buffer_size: Size of the skip replay buffer (default: ``buffer_size``). Each primitive step adds
        as many skip transitions as there are start states in the current repeat (1 to J)
    :param learning_rate: The learning rate (one optimizer over both networks), it can be a function of the
        current progress remaining (from 1 to 0)
    :param buffer_size: Size of the (one-step) replay buffer
    :param learning_starts: Primitive steps of uniformly random decisions (random action and skip) before learning
    :param batch_size: Minibatch size of each gradient update (for each of the two buffers)
    :param tau: The soft update coefficient of the behaviour target network (1: hard update)
    :param gamma: The discount factor (per primitive step)
    :param train_freq: Update the model every ``train_freq`` primitive steps (or ``(n, "episode")``)
    :param gradient_steps: Gradient steps after each rollout; -1: as many as primitive steps in the rollout
    :param replay_buffer_class: Class of the one-step replay buffer (default ``ReplayBuffer``)
    :param replay_buffer_kwargs: Keyword arguments of the one-step replay buffer
    :param optimize_memory_usage: Memory-efficient one-step replay buffer (the skip buffer stores both
        observations)
    :param target_update_interval: Update the behaviour target network every ``target_update_interval``
        primitive steps
    :param exploration_fraction: Fraction of the training period over which epsilon is reduced
    :param exploration_initial_eps: Initial epsilon (for both the action and the skip)
    :param exploration_final_eps: Final epsilon
    :param max_grad_norm: Maximum gradient norm, applied to each network's parameters separately
    :param stats_window_size: Window size of the rollout logging (episodes)
    :param tensorboard_log: The log location for tensorboard (if None, no logging)
    :param policy_kwargs: Additional arguments of the policy (see :class:`TempoDQNPolicy`: ``net_arch``,
        ``skip_net_arch``, ``share_features_extractor``, ...)
    :param verbose: Verbosity level: 0 none, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {  # type: ignore[assignment]
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
    }
    policy: TempoDQNPolicy  # type: ignore[assignment]
    skip_net: SkipQNetwork
    skip_replay_buffer: SkipReplayBuffer

    def __init__(
        self,
        policy: str | type[TempoDQNPolicy],
        env: GymEnv | str,
        skip_dim: int = 10,
        skip_buffer_size: int | None = None,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        self.skip_dim = check_skip_dim(skip_dim)
        if skip_buffer_size is not None and (
            isinstance(skip_buffer_size, bool) or not isinstance(skip_buffer_size, (int, np.integer)) or skip_buffer_size < 1
        ):
            raise ValueError(f"skip_buffer_size must be an int >= 1 or None (= buffer_size), got {skip_buffer_size!r}")
        self.skip_buffer_size = skip_buffer_size
        policy_kwargs = dict(policy_kwargs or {})
        if policy_kwargs.get("skip_dim", self.skip_dim) != self.skip_dim:
            raise ValueError(
                f"skip_dim mismatch: skip_dim={self.skip_dim} but policy_kwargs has skip_dim={policy_kwargs['skip_dim']}; "
                "pass skip_dim to TempoDQN only"
            )
        if env is not None:
            env = self.check_raw_env(env)
        self._num_decisions = 0
        self._log_steps = 0
        self._log_decisions = 0
        self._repeat_actions: np.ndarray | None = None
        self._repeat_remaining: np.ndarray | None = None
        self._skip_starts: list[list[_SkipStart]] | None = None
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ environment and model
    @staticmethod
    def check_raw_env(env: GymEnv | str) -> GymEnv:
        """
        Check that ``env`` is a raw env TempoDQN can train on (an id is made with ``gym.make``).

        :param env: Env id, gymnasium env or VecEnv
        :return: The env
        :raises ValueError: for a LazyAct-wrapped env (TempoDQN executes the repeats itself)
        :raises TypeError: for a non-``Discrete`` action space or ``Dict`` observations
        """
        if isinstance(env, str):
            env = gym.make(env)
        if isinstance(env, VecEnv):
            lazy_wrapped = any(env.env_is_wrapped(LazyActWrapper))
        elif isinstance(env, gym.Env):
            lazy_wrapped = is_wrapped(env, LazyActWrapper)
        else:
            raise TypeError(f"env must be an env id, a gymnasium.Env or a VecEnv, got {type(env).__name__}")
        if lazy_wrapped:
            raise ValueError(
                "env is LazyAct-wrapped: TempoDQN trains on the raw env and executes the action repeats itself, "
                "primitive step by primitive step; pass the plain env (or make_lazy_vec_env(..., lazy_wrapper=False))"
            )
        check_discrete_action_space(env.action_space, name="env.action_space")
        if isinstance(env.observation_space, spaces.Dict):
            raise TypeError(
                f"env.observation_space must not be a Dict (TempoDQN supports MlpPolicy and CnnPolicy), "
                f"got {env.observation_space}"
            )
        return env

    def _setup_model(self) -> None:
        self.policy_kwargs["skip_dim"] = self.skip_dim
        super()._setup_model()
        if not isinstance(self.policy, TempoDQNPolicy):
            raise TypeError(f"policy must be a TempoDQNPolicy, got {type(self.policy).__name__}")
        self.skip_replay_buffer = SkipReplayBuffer(
            self.skip_buffer_size if self.skip_buffer_size is not None else self.buffer_size,
            self.observation_space,
            self.action_space,
            device=self.device,
        )
        self._repeat_actions = self._repeat_remaining = self._skip_starts = None

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.skip_net = self.policy.skip_net

    @property
    def max_skip(self) -> int:
        """K = skip_dim - 1, the largest skip length."""
        return self.skip_dim - 1

    @property
    def num_decisions(self) -> int:
        """Decisions made in training so far (each starts a repeat of 1 to ``skip_dim`` primitive steps)."""
        return self._num_decisions

    def _reset_repeats(self, n_envs: int) -> None:
        """Forget the current repeats: every env makes a new decision at its next step."""
        self._repeat_actions = np.zeros(n_envs, dtype=np.int64)
        self._repeat_remaining = np.zeros(n_envs, dtype=np.int64)
        self._skip_starts = [[] for _ in range(n_envs)]

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        assert self.env is not None
        if reset_num_timesteps or self._repeat_remaining is None or len(self._repeat_remaining) != self.env.num_envs:
            self._reset_repeats(self.env.num_envs)
        return result

    # ------------------------------------------------------------------ acting
    def _sample_decisions(self, observations: np.ndarray, learning_starts: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Epsilon-greedy decisions for a batch of observations: the action from the behaviour Q-network, then the
        skip length from the skip Q-network given that action (each replaced by a uniformly random one with
        probability epsilon; both random before ``learning_starts``).

        :param observations: Observations of the envs that decide now
        :param learning_starts: Primitive steps of random decisions
        :return: Actions and skip lengths, shape ``(batch,)`` each
        """
        n_batch = len(observations)
        if self.num_timesteps < learning_starts:
            actions = np.array([self.action_space.sample() for _ in range(n_batch)], dtype=np.int64)
            return actions, np.random.randint(self.skip_dim, size=n_batch)
        obs_tensor, _ = self.policy.obs_to_tensor(observations)
        with th.no_grad():
            q_values, features = self.policy.q_values_and_features(obs_tensor)
            actions = q_values.argmax(dim=1).reshape(-1)
            random_actions = np.random.rand(n_batch) < self.exploration_rate
            if random_actions.any():
                sampled = [self.action_space.sample() for _ in range(int(random_actions.sum()))]
                actions[th.as_tensor(random_actions, device=actions.device)] = th.as_tensor(sampled, device=actions.device)
            skips = self.policy.skip_q_values(obs_tensor, actions, features).argmax(dim=1).reshape(-1)
        skips_np = skips.cpu().numpy().astype(np.int64)
        random_skips = np.random.rand(n_batch) < self.exploration_rate
        skips_np[random_skips] = np.random.randint(self.skip_dim, size=int(random_skips.sum()))
        return actions.cpu().numpy().astype(np.int64), skips_np

    def _decide_where_needed(self, learning_starts: int) -> None:
        """Start a new repeat in every env whose repeat has ended."""
        assert self._repeat_remaining is not None and self._repeat_actions is not None and self._skip_starts is not None
        deciding = np.flatnonzero(self._repeat_remaining == 0)
        if deciding.size == 0:
            return
        assert isinstance(self._last_obs, np.ndarray), "TempoDQN supports array observations only"
        actions, skips = self._sample_decisions(self._last_obs[deciding], learning_starts)
        self._repeat_actions[deciding] = actions
        self._repeat_remaining[deciding] = skips + 1
        for index in deciding:
            self._skip_starts[index] = []
        self._num_decisions += int(deciding.size)
        self._log_decisions += int(deciding.size)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        A decision per observation, as the flat composite action ``[j, a]`` (repeat ``a`` for ``j + 1`` steps):
        greedy, or (``deterministic=False``) uniformly random with probability ``exploration_rate``, as DQN's.

        :param observation: The input observation(s)
        :param state: Unused (no recurrent policy)
        :param episode_start: Unused
        :param deterministic: Whether or not to return greedy decisions
        :return: The decision(s) and the state (None)
        """
        if not deterministic and np.random.rand() < self.exploration_rate:

            def sample() -> np.ndarray:
                return np.array([np.random.randint(self.skip_dim), self.action_space.sample()], dtype=np.int64)

            if self.policy.is_vectorized_observation(observation):
                n_batch = len(observation[next(iter(observation.keys()))] if isinstance(observation, dict) else observation)
                return np.stack([sample() for _ in range(n_batch)]), state
            return sample(), state
        return self.policy.predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------------ collecting
    def _original_step_data(
        self, new_obs: np.ndarray, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        :return: The unnormalised next observations (terminal observations where an episode ended) and rewards
        """
        if self._vec_normalize_env is not None:
            next_obs = deepcopy(self._vec_normalize_env.get_original_obs())
            rewards = self._vec_normalize_env.get_original_reward()
        else:
            next_obs = deepcopy(new_obs)
        for index, done in enumerate(dones):
            if done and infos[index].get("terminal_observation") is not None:
                terminal = infos[index]["terminal_observation"]
                if self._vec_normalize_env is not None:
                    terminal = self._vec_normalize_env.unnormalize_obs(terminal)
                next_obs[index] = terminal
        return next_obs, rewards

    def _open_skip_starts(self) -> None:
        """Register the current observation of every env as a start state of its current repeat."""
        assert self._skip_starts is not None
        last_obs = self._last_original_obs if self._vec_normalize_env is not None else self._last_obs
        assert isinstance(last_obs, np.ndarray)
        for index, starts in enumerate(self._skip_starts):
            starts.append(_SkipStart(np.array(last_obs[index])))

    def _store_skip_transitions(
        self, new_obs: np.ndarray, rewards: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> None:
        """
        After a primitive step: extend every start state of each env's current repeat by that step and store the
        skip-connection transition from it to the new observation.
        """
        assert self._skip_starts is not None and self._repeat_actions is not None
        next_obs, original_rewards = self._original_step_data(new_obs, rewards, dones, infos)
        for index, starts in enumerate(self._skip_starts):
            reward = float(original_rewards[index])
            for start in starts:
                start.reward += start.discount * reward
                start.discount *= self.gamma
                start.n_steps += 1
            n_rows = len(starts)
            terminated = bool(dones[index]) and not infos[index].get("TimeLimit.truncated", False)
            self.skip_replay_buffer.add(
                np.stack([start.obs for start in starts]),
                np.repeat(np.asarray(next_obs[index])[None], n_rows, axis=0),
                np.full(n_rows, self._repeat_actions[index]),
                np.array([start.n_steps - 1 for start in starts]),
                np.array([start.reward for start in starts]),
                np.full(n_rows, float(terminated)),
                np.array([start.discount for start in starts]),
            )

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """
        Collect primitive steps into both replay buffers. Envs whose repeat has ended decide (one batched forward
        pass of both Q-networks); every env then executes its current action for one primitive step.

        :param env: The training environment (raw, not LazyAct-wrapped)
        :param callback: Callback called at each primitive step (and at the start and end of the rollout)
        :param train_freq: Primitive steps (or episodes) to collect
        :param replay_buffer: The one-step replay buffer
        :param action_noise: Unused (must be None)
        :param learning_starts: Primitive steps of random decisions before learning
        :param log_interval: Log every ``log_interval`` episodes
        :return: Steps and episodes collected, and whether to continue training
        """
        self.policy.set_training_mode(False)
        num_collected_steps, num_collected_episodes = 0, 0
        assert isinstance(env, VecEnv), "You must pass a VecEnv"
        assert train_freq.frequency > 0, "Should at least collect one step or episode."
        if env.num_envs > 1:
            assert train_freq.unit == TrainFrequencyUnit.STEP, "You must use only one env when doing episodic training."
        if self._repeat_remaining is None or len(self._repeat_remaining) != env.num_envs:
            self._reset_repeats(env.num_envs)
        assert self._repeat_remaining is not None and self._repeat_actions is not None and self._skip_starts is not None

        callback.on_rollout_start()
        continue_training = True
        while should_collect_more_steps(train_freq, num_collected_steps, num_collected_episodes):
            self._decide_where_needed(learning_starts)
            actions = self._repeat_actions.copy()
            self._open_skip_starts()
            new_obs, rewards, dones, infos = env.step(actions)
            self._repeat_remaining -= 1

            self.num_timesteps += env.num_envs
            self._log_steps += env.num_envs
            num_collected_steps += 1

            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False)

            self._update_info_buffer(infos, dones)
            self._store_skip_transitions(new_obs, rewards, dones, infos)  # type: ignore[arg-type]
            self._store_transition(replay_buffer, actions, new_obs, rewards, dones, infos)  # type: ignore[arg-type]
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            # target network update and exploration schedule, per primitive step
            self._on_step()

            for index, done in enumerate(dones):
                if done:
                    self._repeat_remaining[index] = 0
                    self._skip_starts[index] = []
                    num_collected_episodes += 1
                    self._episode_num += 1
                    if log_interval is not None and self._episode_num % log_interval == 0:
                        self.dump_logs()
        callback.on_rollout_end()
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training)

    def dump_logs(self) -> None:
        """Write log data, with ``lazyact/decisions`` and the ``lazyact/skip_ratio`` since the previous dump."""
        self.logger.record("lazyact/decisions", self._num_decisions)
        if self._log_steps > 0:
            self.logger.record("lazyact/skip_ratio", max(0.0, 1.0 - self._log_decisions / self._log_steps))
            self._log_steps = self._log_decisions = 0
        super().dump_logs()

    # ------------------------------------------------------------------ training
    def skip_targets(self, samples: SkipReplayBufferSamples) -> th.Tensor:
        """
        TempoRL's skip Q-target ``R + (1 - d) gamma^n Q_target(s', argmax_a Q(s', a))``.

        :param samples: Skip-connection transitions
        :return: Targets, shape ``(batch, 1)``
        """
        with th.no_grad():
            next_actions = self.q_net(samples.next_observations).argmax(dim=1, keepdim=True)
            next_q_values = th.gather(self.q_net_target(samples.next_observations), dim=1, index=next_actions)
            return samples.rewards + (1 - samples.dones) * samples.discounts * next_q_values

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        Gradient steps on both losses: the behaviour Q on one-step transitions (the DQN target), the skip Q on
        skip-connection transitions (:meth:`skip_targets`); Huber losses, summed, one optimizer step each.

        :param gradient_steps: Number of gradient steps
        :param batch_size: Minibatch size for each of the two buffers
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        skip_only_parameters = self.policy.skip_only_parameters()

        losses, skip_losses = [], []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            with th.no_grad():
                next_q_values, _ = self.q_net_target(replay_data.next_observations).max(dim=1)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values.reshape(-1, 1)
            current_q_values = th.gather(self.q_net(replay_data.observations), dim=1, index=replay_data.actions.long())
            loss = F.smooth_l1_loss(current_q_values, target_q_values)

            skip_data = self.skip_replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            target_skip_values = self.skip_targets(skip_data)
            current_skip_values = th.gather(
                self.skip_net(skip_data.observations, skip_data.actions), dim=1, index=skip_data.skips.long()
            )
            skip_loss = F.smooth_l1_loss(current_skip_values, target_skip_values)
            losses.append(loss.item())
            skip_losses.append(skip_loss.item())

            self.policy.optimizer.zero_grad()
            (loss + skip_loss).backward()
            th.nn.utils.clip_grad_norm_(self.q_net.parameters(), self.max_grad_norm)
            th.nn.utils.clip_grad_norm_(skip_only_parameters, self.max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self.logger.record("train/skip_loss", np.mean(skip_losses))

    def learn(
        self: SelfTempoDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "TempoDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTempoDQN:
        """
        Train for ``total_timesteps`` primitive environment steps (see SB3's ``learn``).

        With ``reset_num_timesteps=False`` training resumes: timesteps, decisions and the current repeats carry on.
        """
        if reset_num_timesteps:
            self._num_decisions = 0
            self._log_steps = self._log_decisions = 0
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ saving
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfTempoDQN],
        path: str,
        env: GymEnv | str | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfTempoDQN:
        """
        Load a TempoDQN model (see SB3's ``load``): the networks (behaviour Q, its target, skip Q), the optimizer
        and the counters; not the replay buffers. An env id is made with ``gym.make``.

        :raises ValueError: / TypeError: for an env TempoDQN cannot train on (see :meth:`check_raw_env`)
        """
        if env is not None:
            env = cls.check_raw_env(env)
        return super().load(  # type: ignore[return-value]
            path,
            env=env,  # type: ignore[arg-type]
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "skip_net",
            "skip_replay_buffer",
            "_repeat_actions",
            "_repeat_remaining",
            "_skip_starts",
        ]


__all__ = ["TempoDQN"]
