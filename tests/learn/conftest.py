"""Fixtures shared by the tests of singer.learn."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    # Results are reproducible per thread count; one thread also avoids spin-waits under load.
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
