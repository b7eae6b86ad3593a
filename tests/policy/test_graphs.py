"""singer.policy.graphs and the exported folder agree on the opset."""

from singer.deploy import manifest
from singer.policy import graphs


def test_the_graphs_opset_is_the_exported_folders():
    assert graphs.OPSET == manifest.OPSET >= 18
