import pytest

from singer.perception.text import TextEncoder


@pytest.fixture(scope="session")
def text_encoder():
    """One real MiniLM encoder per test process, so each xdist worker loads it once (a few seconds)."""
    return TextEncoder()


@pytest.fixture(autouse=True, scope="package")
def one_torch_thread():
    """Two torch threads on a loaded 2-core machine contend and run several times slower."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
