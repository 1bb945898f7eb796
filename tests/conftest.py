"""Fixtures shared by the test packages."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """Run a test on one torch thread (restored afterwards): the tiny models are as fast on one
    thread as on two shared cores, and far more stable."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
