"""Run the strategy tests on one torch thread (restored afterwards): the tiny model is faster on
one thread than on two shared cores."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
