"""The one place where LazyMAPPO works around SuperSuit 3.11's faults and takes SuperSuit's vectorised envs apart.

Two faults of SuperSuit 3.11 matter to a lazy learner, whose decisions end at per-agent episode ends and are
bootstrapped with ``gamma^n V(s_end)`` when the episode was truncated:

1. **Truncation is lost on the way to SB3.** ``pettingzoo_env_to_vec_env_v1`` (``MarkovVectorEnv``) followed by
   ``concat_vec_envs_v1(..., base_class="stable_baselines3")`` reports ``dones = terminations | truncations`` and never
   sets ``info["TimeLimit.truncated"]``, so an episode cut by ``max_cycles`` looks terminated and is never
   bootstrapped. LazyMAPPO therefore never steps through ``MarkovVectorEnv``: given such a vectorised env, it takes
   out the ParallelEnv copies it holds (:func:`parallel_envs_of`) and steps them itself, reading PettingZoo's
   per-agent ``truncations``.
2. **black_death_v3 combines terminations and truncations with AND.** Its ``step`` ends the episode only when every
   agent is both terminated *and* truncated, and then reports the end as both. An episode cut by ``max_cycles`` runs
   on for a phantom step past its end (all agents zeroed), and its end is flagged as a termination, so it is never
   bootstrapped either. :func:`fix_supersuit_faults` gives every ``black_death_v3`` layer of an env the corrected
   ``step`` of :class:`FixedBlackDeath`: the episode ends when every agent of the wrapped env is terminated *or*
   truncated, and each agent's end is reported as what it was (truncated if the wrapped env truncated it at the
   end, terminated if it died).
"""

from typing import Any

import numpy as np
from pettingzoo.utils.env import ParallelEnv

try:  # SuperSuit is part of the [marl] extra; without it there is nothing to fix
    from supersuit.multiagent_wrappers.black_death import black_death_par
except ImportError:  # pragma: no cover - exercised only without SuperSuit
    black_death_par = None


def _black_death_step(wrapper: Any, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
    """
    ``black_death_v3``'s step with the episode's end decided by OR: dead agents get zero observations and zero
    rewards until every agent of the wrapped env is done (terminated or truncated); at that step each agent is
    reported truncated if the wrapped env truncated it then, else terminated (it died, now or earlier).

    :param wrapper: The ``black_death_par`` instance
    :param actions: An action per agent of the wrapper (dead agents' actions are dropped)
    :return: PettingZoo's ``(observations, rewards, terminations, truncations, infos)``
    """
    inner = wrapper.env
    active_actions = {agent: actions[agent] for agent in inner.agents}
    observations, rewards, _, truncations, infos = inner.step(active_actions)
    zeros = {
        agent: np.zeros_like(wrapper.observation_space(agent).low) for agent in wrapper.agents if agent not in observations
    }
    episode_over = not inner.agents
    all_observations = {**zeros, **observations}
    all_rewards = {**dict.fromkeys(wrapper.agents, 0.0), **rewards}
    all_infos = {**{agent: {} for agent in wrapper.agents}, **infos}
    truncated = {agent: bool(episode_over and truncations.get(agent, False)) for agent in wrapper.agents}
    terminated = {agent: bool(episode_over and not truncated[agent]) for agent in wrapper.agents}
    if episode_over:
        wrapper.agents.clear()
    return all_observations, all_rewards, terminated, truncated, all_infos


if black_death_par is not None:

    class FixedBlackDeath(black_death_par):  # type: ignore[misc, valid-type]
        """SuperSuit's ``black_death_par`` with the corrected :func:`_black_death_step` (see the module docstring)."""

        def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
            return _black_death_step(self, actions)


def _wrapper_chain(env: Any) -> list[Any]:
    chain, seen = [], set()
    while env is not None and id(env) not in seen:
        chain.append(env)
        seen.add(id(env))
        env = getattr(env, "env", None)
    return chain


def fix_supersuit_faults(env: ParallelEnv) -> ParallelEnv:
    """
    Give each ``black_death_v3`` layer of ``env`` the corrected step (:class:`FixedBlackDeath`), in place.

    :param env: A ParallelEnv, possibly wrapped by SuperSuit
    :return: ``env``
    """
    if black_death_par is None:
        return env
    for layer in _wrapper_chain(env):
        if type(layer) is black_death_par:
            layer.__class__ = FixedBlackDeath
    return env


def is_supersuit_vec_env(candidate: Any) -> bool:
    """
    :param candidate: What the user passed as ``env_fn`` (or what it returned)
    :return: Whether it is one of SuperSuit's vectorised envs (``pettingzoo_env_to_vec_env_v1``,
        ``concat_vec_envs_v1`` with any ``base_class``)
    """
    return type(candidate).__module__.startswith("supersuit.vector")


SUPERSUIT_VEC_ENV_ADVICE = (
    "pass env_fn=lambda: <your ParallelEnv with its SuperSuit wrappers, before pettingzoo_env_to_vec_env_v1>, "
    "n_envs=<number of copies> and num_workers=<processes> instead of concat_vec_envs_v1(num_cpus=...)"
)


def parallel_envs_of(vec_env: Any) -> list[ParallelEnv]:
    """
    The ParallelEnv copies inside a SuperSuit vectorised env that steps them in this process
    (``pettingzoo_env_to_vec_env_v1`` and ``concat_vec_envs_v1(..., num_cpus=0)``, under any ``base_class``), so that
    LazyMAPPO can step them itself (see the module docstring, fault 1). Each copy keeps its agents together (one
    env of the centralised critic) and is fixed with :func:`fix_supersuit_faults`.

    :param vec_env: The SuperSuit vectorised env
    :return: Its ParallelEnv copies, in the vectorised env's order
    :raises ValueError: for a vectorised env that steps its copies in worker processes (``num_cpus >= 1``), whose
        ParallelEnvs this process cannot reach, or any other SuperSuit vectorised env
    """
    layer = vec_env
    for _ in range(4):  # SB3VecEnvWrapper / SBVecEnvWrapper hold the ConcatVecEnv as venv
        if hasattr(layer, "venv") and not hasattr(layer, "vec_envs") and not hasattr(layer, "par_env"):
            layer = layer.venv
    if hasattr(layer, "par_env"):
        markov_envs = [layer]
    elif hasattr(layer, "vec_envs"):
        markov_envs = list(layer.vec_envs)
    else:
        raise ValueError(
            f"env_fn is a SuperSuit vectorised env ({type(vec_env).__name__} over {type(layer).__name__}) that steps its "
            f"copies in worker processes, where LazyMAPPO cannot reach their ParallelEnvs: {SUPERSUIT_VEC_ENV_ADVICE}"
        )
    envs = []
    for markov in markov_envs:
        if not hasattr(markov, "par_env"):
            raise ValueError(
                f"env_fn is a SuperSuit vectorised env over {type(markov).__name__}, not over "
                f"pettingzoo_env_to_vec_env_v1 of a ParallelEnv: {SUPERSUIT_VEC_ENV_ADVICE}"
            )
        envs.append(fix_supersuit_faults(markov.par_env))
    return envs
