import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("OMP_NUM_THREADS", "2")


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tests share 2 cores with other jobs: one intra-op thread avoids OpenMP spin-waiting on a busy core
    (measured here 8x faster per training step under load than 2 threads)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
