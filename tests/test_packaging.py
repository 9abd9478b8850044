import subprocess
import sys

# Block PettingZoo in a fresh interpreter, as on a machine without the multi-agent extra
WITHOUT_PETTINGZOO = """
import sys
sys.modules["pettingzoo"] = None
import sb3_lazyact
from sb3_lazyact import LazyPPO, evaluate_lazy_policy
model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, n_steps=16, batch_size=16, seed=0).learn(32)
result = evaluate_lazy_policy(model, "CartPole-v1", n_eval_episodes=1)
assert result["steps"] > 0
try:
    sb3_lazyact.LazyMAPPO
except ImportError as error:
    print("IMPORT ERROR:", error)
"""


def test_lazy_ppo_works_without_the_multi_agent_extra():
    completed = subprocess.run([sys.executable, "-c", WITHOUT_PETTINGZOO], capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr
    assert "IMPORT ERROR: sb3_lazyact.LazyMAPPO needs the multi-agent extra" in completed.stdout
    assert "pip install 'sb3-lazyact[marl]'" in completed.stdout


def test_lazy_mappo_is_exported_at_the_top_level():
    import sb3_lazyact
    from sb3_lazyact.mappo import LazyMAPPO

    assert sb3_lazyact.LazyMAPPO is LazyMAPPO
    assert "LazyMAPPO" in sb3_lazyact.__all__
