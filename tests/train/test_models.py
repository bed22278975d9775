import torch
from torch import nn

from train.encoding import positional_encoding
from train.models import ImageMLP, ImageMLPConfig, NerfConfig, NerfMLP


def test_image_mlp_layers_and_activations():
    model = ImageMLP(ImageMLPConfig(num_frequencies=6, filter_size=128))
    linears = [m for m in model.layers if isinstance(m, nn.Linear)]
    assert [(l.in_features, l.out_features) for l in linears] == [(26, 128), (128, 128), (128, 3)]
    kinds = [type(m) for m in model.layers]
    assert kinds == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear, nn.Sigmoid]
    out = model(torch.randn(10, 26) * 100)
    assert out.shape == (10, 3) and (out >= 0).all() and (out <= 1).all()


def test_image_mlp_no_encoding_takes_raw_coords():
    model = ImageMLP(ImageMLPConfig(num_frequencies=0, filter_size=16))
    assert model.layers[0].in_features == 2
    coords = torch.rand(5, 2)
    torch.testing.assert_close(model.forward_coords(coords), model(coords), atol=0, rtol=0)


def test_xavier_uniform_bounds():
    model = ImageMLP(ImageMLPConfig(6, 128))
    w = model.layers[2].weight
    bound = (6.0 / (128 + 128)) ** 0.5
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound


def test_nerf_layer_shapes_match_figure_4():
    model = NerfMLP(NerfConfig())
    shapes = [(l.in_features, l.out_features) for l in model.trunk]
    assert shapes == [(63, 256)] + [(256, 256)] * 4 + [(256 + 63, 256)] + [(256, 256)] * 2
    assert (model.sigma_head.in_features, model.sigma_head.out_features) == (256, 1)
    assert (model.feature_head.in_features, model.feature_head.out_features) == (256, 256)
    assert (model.color_layer.in_features, model.color_layer.out_features) == (256 + 27, 128)
    assert (model.rgb_head.in_features, model.rgb_head.out_features) == (128, 3)
    rgb, sigma = model(torch.randn(4, 63), torch.randn(4, 27))
    assert rgb.shape == (4, 3) and sigma.shape == (4,)


def test_skip_feeds_layer_6():
    # record the input of every trunk layer: layer 6 (index 5) must see [h5, γ(x)]
    model = NerfMLP(NerfConfig())
    seen = {}
    for index, layer in enumerate(model.trunk):
        layer.register_forward_hook(lambda m, inp, out, i=index: seen.__setitem__(i, inp[0]))
    x = torch.randn(3, 63)
    model(x, torch.randn(3, 27))
    torch.testing.assert_close(seen[5][:, 256:], x, atol=0, rtol=0)
    assert all(seen[i].shape[-1] == 256 for i in (1, 2, 3, 4, 6, 7))


def test_sigma_has_no_activation_and_rgb_is_sigmoid():
    torch.manual_seed(0)  # before the model: its initial weights must not depend on test order
    model = NerfMLP(NerfConfig(width=32, color_width=16))
    rgb, sigma = model(torch.randn(2000, 63) * 3, torch.randn(2000, 27))
    assert (sigma < 0).any(), "raw σ must be able to go negative (ReLU is in compositing)"
    assert (rgb > 0).all() and (rgb < 1).all()


def test_forward_raw_encodes_and_normalises():
    model = NerfMLP(NerfConfig(width=32, color_width=16))
    points, dirs = torch.randn(6, 3), torch.randn(6, 3) * 5
    unit = dirs / dirs.norm(dim=-1, keepdim=True)
    expected = model(positional_encoding(points, 10), positional_encoding(unit, 4))
    for a, b in zip(model.forward_raw(points, dirs), expected):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
