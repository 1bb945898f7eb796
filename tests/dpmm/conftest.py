"""Run the DPMM tests single-threaded (restored afterwards): on a shared 2-core box torch's
intra-op thread pool spins against other jobs and was 10x slower than one thread.
Set ``DELL_DPMM_TEST_THREADS`` to override."""

import os

import pytest
import torch


@pytest.fixture(autouse=True)
def _dpmm_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(int(os.environ.get("DELL_DPMM_TEST_THREADS", "1")))
    yield
    torch.set_num_threads(before)
