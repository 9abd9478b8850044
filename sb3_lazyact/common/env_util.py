"""Helpers that build LazyAct environments with the wrappers in the right order."""

import os
from collections.abc import Callable
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecEnvWrapper

from sb3_lazyact.common.wrappers import LazyActWrapper, check_gamma, check_max_skip

# The attribute under which make_lazy_vec_env records, on the VecEnv it builds, how to build one more env like its envs
# without the LazyActWrapper (the raw env the deployed policy runs on; see evaluation_env_maker)
EVALUATION_ENV_ATTRIBUTE = "lazyact_evaluation_env_maker"


def stack_frames_last_axis(env: gym.Env, n_stack: int) -> gym.Env:
    """
    Stack the last ``n_stack`` observations along the last axis, as SB3's ``VecFrameStack`` does,
    but per primitive step inside one environment (so frames skipped by a repeat are still stacked).

    :param env: Environment with a ``Box`` observation space
    :param n_stack: Number of frames to stack
    :return: The wrapped environment
    """
    if not isinstance(n_stack, int) or isinstance(n_stack, bool) or n_stack < 1:
        raise ValueError(f"frame_stack must be an int >= 1, got {n_stack!r}")
    if not isinstance(env.observation_space, spaces.Box):
        raise TypeError(f"frame_stack needs a Box observation space, got {env.observation_space}")
    inner_space = env.observation_space
    stacked = gym.wrappers.FrameStackObservation(env, n_stack)
    low = np.concatenate([inner_space.low] * n_stack, axis=-1)
    high = np.concatenate([inner_space.high] * n_stack, axis=-1)
    space = spaces.Box(low=low, high=high, dtype=inner_space.dtype)
    return gym.wrappers.TransformObservation(stacked, lambda obs: np.concatenate(list(obs), axis=-1), observation_space=space)


def make_lazy_wrapper(
    max_skip: int = 9,
    gamma: float = 0.99,
    wrapper_class: Callable[..., gym.Env] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
    atari: bool = False,
    atari_wrapper_kwargs: dict[str, Any] | None = None,
    frame_stack: int | None = None,
    lazy_wrapper: bool = True,
) -> Callable[[gym.Env], gym.Env]:
    """
    A function that wraps a (monitored) env as ``wrapper_class`` -> Atari preprocessing -> frame
    stacking -> :class:`LazyActWrapper`, each inner wrapper acting per primitive step.

    :param max_skip: Largest skip length K
    :param gamma: Discount used inside one decision (must equal the algorithm's)
    :param wrapper_class: Optional user wrapper applied first (innermost after ``Monitor``)
    :param wrapper_kwargs: Keyword arguments for ``wrapper_class``
    :param atari: Apply SB3's ``AtariWrapper``
    :param atari_wrapper_kwargs: Keyword arguments for ``AtariWrapper``
    :param frame_stack: Number of frames to stack inside the env (None: no stacking)
    :param lazy_wrapper: Add the LazyActWrapper last; False gives the raw env the same preprocessing,
        for deployment with :class:`sb3_lazyact.LazyRunner`
    :return: The wrapping function
    """
    max_skip = check_max_skip(max_skip)
    gamma = check_gamma(gamma)

    def _wrap(env: gym.Env) -> gym.Env:
        if wrapper_class is not None:
            env = wrapper_class(env, **(wrapper_kwargs or {}))
        if atari:
            from stable_baselines3.common.atari_wrappers import AtariWrapper

            env = AtariWrapper(env, **(atari_wrapper_kwargs or {}))
        if frame_stack is not None:
            env = stack_frames_last_axis(env, frame_stack)
        return LazyActWrapper(env, max_skip=max_skip, gamma=gamma) if lazy_wrapper else env

    return _wrap


def make_lazy_env(
    env_id: str | Callable[..., gym.Env],
    max_skip: int = 9,
    gamma: float = 0.99,
    env_kwargs: dict[str, Any] | None = None,
    monitor_file: str | None = None,
    **wrapper_options: Any,
) -> gym.Env:
    """
    Create one LazyAct environment: ``Monitor`` (primitive steps, raw rewards) inside the
    optional wrappers, inside :class:`LazyActWrapper`.

    :param env_id: Env id or a callable returning an env
    :param max_skip: Largest skip length K
    :param gamma: Discount used inside one decision (must equal the algorithm's)
    :param env_kwargs: Keyword arguments for the env constructor
    :param monitor_file: Optional path of the Monitor csv
    :param wrapper_options: ``wrapper_class``, ``wrapper_kwargs``, ``atari``, ``atari_wrapper_kwargs``,
        ``frame_stack`` (see :func:`make_lazy_wrapper`)
    :return: The wrapped env
    """
    env_kwargs = env_kwargs or {}
    env = gym.make(env_id, **env_kwargs) if isinstance(env_id, str) else env_id(**env_kwargs)
    env = Monitor(env, filename=monitor_file)
    return make_lazy_wrapper(max_skip=max_skip, gamma=gamma, **wrapper_options)(env)


def make_lazy_vec_env(
    env_id: str | Callable[..., gym.Env],
    n_envs: int = 1,
    max_skip: int = 9,
    gamma: float = 0.99,
    seed: int | None = None,
    start_index: int = 0,
    monitor_dir: str | None = None,
    wrapper_class: Callable[..., gym.Env] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
    atari: bool = False,
    atari_wrapper_kwargs: dict[str, Any] | None = None,
    frame_stack: int | None = None,
    lazy_wrapper: bool = True,
) -> VecEnv:
    """
    SB3's ``make_vec_env`` for LazyAct: each env is ``Monitor`` -> ``wrapper_class`` -> (Atari
    preprocessing) -> (frame stacking) -> :class:`LazyActWrapper`. Do not add ``VecFrameStack`` on
    top: it would stack decisions, not frames. Use ``frame_stack`` instead.

    :param env_id: Env id or a callable returning an env
    :param n_envs: Number of envs
    :param max_skip: Largest skip length K
    :param gamma: Discount used inside one decision (must equal the algorithm's)
    :param seed: Initial seed
    :param start_index: Start rank index
    :param monitor_dir: Folder for the Monitor csv files
    :param wrapper_class: User wrapper applied right after ``Monitor``
    :param env_kwargs: Keyword arguments for the env constructor
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv``
    :param vec_env_kwargs: Keyword arguments for the VecEnv class
    :param monitor_kwargs: Keyword arguments for ``Monitor``
    :param wrapper_kwargs: Keyword arguments for ``wrapper_class``
    :param atari: Apply SB3's ``AtariWrapper`` inside the LazyAct wrapper
    :param atari_wrapper_kwargs: Keyword arguments for ``AtariWrapper``
    :param frame_stack: Number of frames to stack inside each env
    :param lazy_wrapper: False builds the same envs without the LazyActWrapper (for deployment and
        for evaluating a plain PPO on identical preprocessing)
    :return: The VecEnv. It records how to build one more env like its own, without the LazyActWrapper
        (:func:`evaluation_env_maker`), for the evaluation episodes of ``alpha_measure="calibrated"``
    """
    if monitor_dir is not None:
        os.makedirs(monitor_dir, exist_ok=True)
    vec_env = make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=seed,
        start_index=start_index,
        monitor_dir=monitor_dir,
        wrapper_class=make_lazy_wrapper(
            max_skip=max_skip,
            gamma=gamma,
            wrapper_class=wrapper_class,
            wrapper_kwargs=wrapper_kwargs,
            atari=atari,
            atari_wrapper_kwargs=atari_wrapper_kwargs,
            frame_stack=frame_stack,
            lazy_wrapper=lazy_wrapper,
        ),
        env_kwargs=env_kwargs,
        vec_env_cls=vec_env_cls,
        vec_env_kwargs=vec_env_kwargs,
        monitor_kwargs=monitor_kwargs,
    )
    maker = partial(
        make_lazy_vec_env,
        env_id,
        n_envs=1,
        max_skip=max_skip,
        gamma=gamma,
        wrapper_class=wrapper_class,
        env_kwargs=env_kwargs,
        monitor_kwargs=monitor_kwargs,
        wrapper_kwargs=wrapper_kwargs,
        atari=atari,
        atari_wrapper_kwargs=atari_wrapper_kwargs,
        frame_stack=frame_stack,
        lazy_wrapper=False,
    )
    return record_evaluation_env_maker(vec_env, maker)


def record_evaluation_env_maker(vec_env: VecEnv, maker: Callable[..., VecEnv]) -> VecEnv:
    """
    Record on ``vec_env`` how to build one more of its envs without the LazyActWrapper (see
    :func:`evaluation_env_maker`).

    :param vec_env: The LazyAct VecEnv
    :param maker: A function ``maker(seed=...)`` returning a one-env VecEnv of the raw env
    :return: ``vec_env``
    """
    setattr(vec_env, EVALUATION_ENV_ATTRIBUTE, maker)
    return vec_env


def evaluation_env_maker(env: VecEnv | None) -> Callable[..., VecEnv] | None:
    """
    How to build a new copy of a LazyAct VecEnv's env without its LazyActWrapper, where the VecEnv says so: those
    built by :func:`make_lazy_vec_env` (and LazyPPO from an env id) do, through any ``VecEnvWrapper`` (e.g. a
    ``VecNormalize``) around them.

    :param env: A VecEnv, or None
    :return: A function ``maker(seed=...)`` returning a one-env VecEnv of the raw env (``Monitor`` and the same
        wrappers inside), or None where the VecEnv does not record one
    """
    while isinstance(env, VecEnvWrapper):
        env = env.venv
    return getattr(env, EVALUATION_ENV_ATTRIBUTE, None) if env is not None else None


def make_lazy_atari_env(env_id: str | Callable[..., gym.Env], n_envs: int = 1, frame_stack: int = 4, **kwargs: Any) -> VecEnv:
    """
    The LazyAct analogue of SB3's ``make_atari_env`` + ``VecFrameStack(4)``: Atari preprocessing and
    frame stacking run per primitive step inside each env.

    :param env_id: Atari env id (register ale-py first: ``gymnasium.register_envs(ale_py)``)
    :param n_envs: Number of envs
    :param frame_stack: Number of frames to stack
    :param kwargs: Other arguments of :func:`make_lazy_vec_env`
    :return: The VecEnv
    """
    return make_lazy_vec_env(env_id, n_envs=n_envs, atari=True, frame_stack=frame_stack, **kwargs)
