import pytest
import torch as th


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # On 2-core shared machines torch's default threading degrades badly under contention
    th.set_num_threads(1)
