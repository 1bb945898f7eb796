"""Fixtures shared by the test packages."""

import os

import pytest
import torch

# tests/test_cluster.py's Ray cluster has no auth token: Ray >= 2.59 asks every `ray start` and
# every client for one unless told there is none, and reads the mode when it is imported (which
# torchrl's collectors do), so it is set before any test module loads
os.environ.setdefault("RAY_AUTH_MODE", "disabled")


@pytest.fixture
def one_thread():
    """Run a test on one torch thread (restored afterwards): the tiny models are as fast on one
    thread as on two shared cores, and far more stable."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
