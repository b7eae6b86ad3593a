"""A pilot exported from models with random weights, shared by the tests of this folder."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

# pytest's importlib mode puts no test folder on sys.path; the helpers module sits here.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from deploy_helpers import QUERIES, random_models, write_embeddings  # noqa: E402


@pytest.fixture(autouse=True, scope="package")
def one_torch_thread():
    """Two torch threads on a loaded 2-core machine contend and run several times slower."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def random_pilot(tmp_path_factory):
    """(folder, policy, segmenter, embeddings path): a centroid policy and its segmenter with
    random weights, exported once."""
    from singer.policy.export import export_pilot

    root = tmp_path_factory.mktemp("random-pilot")
    policy, segmenter = random_models(0)
    embeddings = write_embeddings(root / "text_embeddings.npz")
    folder = root / "pilot"
    # The TorchScript exporter (0.3 s a graph; dynamo takes 5-8): these tests check the runtime
    # against torch; the default exporter's graphs are checked on trained weights in
    # test_cli_verbs.py and in tests/policy/test_export.py.
    export_pilot(folder, policy, segmenter, embeddings, queries=list(QUERIES), source={"stage": "test@random"},
                 exporters=("torchscript",))
    return folder, policy, segmenter, embeddings
