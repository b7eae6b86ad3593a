import pytest
import torch

from singer.policy.squeezenet import MIN_INPUT_SIZE, Fire, SqueezeNet11


def test_layout_matches_squeezenet_1_1():
    net = SqueezeNet11()
    # torchvision's squeezenet1_1 has 1,235,496 parameters with 1000 classes.
    assert sum(p.numel() for p in net.parameters()) == 1_235_496
    fires = [m for m in net.features if isinstance(m, Fire)]
    assert [f.squeeze.out_channels for f in fires] == [16, 16, 32, 32, 48, 48, 64, 64]
    assert net.features[0].out_channels == 64 and net.features[0].stride == (2, 2)


@pytest.mark.parametrize("h,w", [(MIN_INPUT_SIZE, MIN_INPUT_SIZE), (36, 64), (72, 128)])
def test_any_resolution_gives_1000_features(h, w):
    net = SqueezeNet11().eval()
    with torch.no_grad():
        y = net(torch.rand(2, 3, h, w))
    assert y.shape == (2, 1000)
    assert torch.all(y >= 0)  # ReLU before the average pool


def test_too_small_input_is_rejected_by_name():
    with pytest.raises(ValueError, match="minimum"):
        SqueezeNet11()(torch.rand(1, 3, MIN_INPUT_SIZE - 1, 64))
