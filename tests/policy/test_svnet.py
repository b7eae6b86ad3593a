import pytest
import torch

from singer.policy.svnet import SVNet, SVNetConfig, command_state_from, vision_state_from

SIZE = (32, 20)  # (W, H): small to keep the tests fast


def _inputs(b=3, size=SIZE, seed=0):
    g = torch.Generator().manual_seed(seed)
    w, h = size
    return (torch.rand(b, 3, h, w, generator=g), torch.rand(b, 5, generator=g), torch.rand(b, 8, generator=g),
            torch.rand(b, 75, generator=g), torch.rand(b, 3, generator=g))


@pytest.mark.parametrize("centroid,width", [(True, 147), (False, 144)])
def test_command_input_width(centroid, width):
    model = SVNet(SVNetConfig(image_size=SIZE, centroid=centroid)).eval()
    assert model.command_input_dim == width
    assert model.command[0].in_features == width
    image, vs, cs, hist, cen = _inputs()
    feats = model.command_features(image, vs, cs, hist, cen)
    assert feats.shape == (3, width)
    out = model(image, vs, cs, hist, cen)
    assert out.shape == (3, 4)
    # layer widths as the paper: history 75-64-32-8, vision 1005-512-256-128, command 100-100-4
    assert [m.out_features for m in model.history.encoder if isinstance(m, torch.nn.Linear)] == [64, 32, 8]
    assert [m.out_features for m in model.vision.mlp if isinstance(m, torch.nn.Linear)] == [512, 256, 128]
    assert model.vision.mlp[0].in_features == 1005
    assert [m.out_features for m in model.command if isinstance(m, torch.nn.Linear)] == [100, 100, 4]


def test_centroid_required_only_when_configured():
    image, vs, cs, hist, cen = _inputs()
    with pytest.raises(ValueError, match="centroid"):
        SVNet(SVNetConfig(image_size=SIZE, centroid=True))(image, vs, cs, hist, None)
    plain = SVNet(SVNetConfig(image_size=SIZE, centroid=False)).eval()
    torch.testing.assert_close(plain(image, vs, cs, hist, cen), plain(image, vs, cs, hist, None))


def test_freeze_history_stops_gradients_and_dropout():
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=SIZE))
    model.freeze_history()
    model.train()
    assert model.frozen_parts == ("history",)
    assert not model.history.training and model.vision.training and model.command.training
    image, vs, cs, hist, cen = _inputs()
    model(image, vs, cs, hist, cen).sum().backward()
    assert all(p.grad is None and not p.requires_grad for p in model.history.parameters())
    assert any(p.grad is not None for p in model.command.parameters())
    model.unfreeze("history")
    assert model.history.training and all(p.requires_grad for p in model.history.parameters())


def test_precomputed_vision_features_give_the_same_command():
    model = SVNet(SVNetConfig(image_size=SIZE)).eval()
    image, vs, cs, hist, cen = _inputs()
    with torch.no_grad():
        vf = model.vision(image, vs)
        torch.testing.assert_close(model(None, vs, cs, hist, cen, vision_features=vf), model(image, vs, cs, hist, cen))


def test_starts_near_hover_and_rejects_bad_config():
    model = SVNet(SVNetConfig(image_size=SIZE))
    assert model.command[-1].bias[0].item() == pytest.approx(0.407, abs=0.01)
    with pytest.raises(ValueError, match="image_kind"):
        SVNetConfig(image_kind="depth")
    with pytest.raises(ValueError, match="image_size"):
        SVNetConfig(image_size=(16, 16))
    with pytest.raises(ValueError, match="part"):
        model.freeze("encoder")
    with pytest.raises(ValueError, match="image must be"):
        model(*_inputs(size=(40, 20)))


def test_state_split():
    s = torch.arange(10.0)[None]
    assert vision_state_from(s).tolist() == [[2, 6, 7, 8, 9]]
    assert command_state_from(s).tolist() == [[2, 3, 4, 5, 6, 7, 8, 9]]


def test_arrival_output_is_optional_and_shares_the_command_features():
    import torch as _torch

    from singer.policy.svnet import SVNet as _SVNet, SVNetConfig as _Config

    plain = _Config(image_size=(64, 36))
    assert "arrival" not in plain.to_dict()  # the paper's policies are written as before
    assert _SVNet(plain).arrival is None
    cfg = _Config(image_size=(64, 36), arrival=True)
    assert _Config.from_dict(cfg.to_dict()) == cfg
    _torch.manual_seed(0)
    model = _SVNet(cfg).eval()
    b = 3
    args = (_torch.rand(b, 3, 36, 64), _torch.rand(b, 5), _torch.rand(b, 8), _torch.rand(b, 75), _torch.rand(b, 3))
    with _torch.no_grad():
        command, logit = model.forward_with_arrival(*args)
        assert logit.shape == (b,) and _torch.equal(command, model(*args))
    with pytest.raises(ValueError, match="no arrival output"):
        _SVNet(plain).forward_with_arrival(*args)
