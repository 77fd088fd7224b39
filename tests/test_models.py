"""Model registry: smoke, exceptions, shapes, numerics, gradients (matcher.nets.models)."""

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

from matcher.nets.feature_net import IMAGENET_MEAN, IMAGENET_STD  # noqa: E402
from matcher.nets.models import MODELS, build_model  # noqa: E402
from matcher.search.similarity import grid_mask  # noqa: E402

torch.set_num_threads(2)


def test_registry_names():
    assert {"base", "base-global", "resnet50", "resnet50-global", "resnet18",
            "resnet18-global"} <= set(MODELS)


@pytest.mark.parametrize("name", ["nope", "Base"])
def test_unknown_model(name):
    with pytest.raises(ValueError, match="unknown model"):
        build_model(name)


def test_unknown_option_and_bad_values():
    with pytest.raises(ValueError, match="unknown options"):
        build_model("base", channels=3)
    with pytest.raises(ValueError, match="too small"):
        build_model("base", input_size=8)


def test_input_checks():
    m = build_model("base")
    with pytest.raises(ValueError, match="64x64"):
        m(torch.rand(1, 3, 32, 32))
    with pytest.raises(ValueError, match="B, 3, H, W"):
        m(torch.rand(1, 1, 64, 64))
    with pytest.raises(TypeError, match="255"):
        m(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_base_shape_paper():
    m = build_model("base")
    assert m(torch.rand(2, 3, 64, 64)).shape == (2, 16, 25, 25)
    assert m.grid == (25, 25)
    convs = [x for x in m.body.modules() if isinstance(x, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride) for c in convs] == [
        (3, 16, (8, 8), (2, 2)), (16, 7, (5, 5), (1, 1)), (7, 256, (1, 1), (1, 1)),
        (256, 16, (1, 1), (1, 1))]


@pytest.mark.parametrize("name,size,grid", [("resnet18", 224, (28, 28)),
                                            ("resnet18", 64, (8, 8)),
                                            ("resnet50", 64, (8, 8))])
def test_resnet_stride8(name, size, grid):
    m = build_model(name, input_size=size, feature_dim=8)
    out = m(torch.rand(1, 3, size, size))
    assert out.shape == (1, 8) + grid
    assert m.grid == grid


def test_resnet50_structure():
    m = build_model("resnet50", input_size=32)
    assert not any(isinstance(x, torch.nn.MaxPool2d) for x in m.trunk)
    assert m.trunk[-1][0].conv2.stride == (1, 1)
    assert m.head[1].fc1.in_channels == 2048 and m.head[1].fc2.out_channels == 16


@pytest.mark.parametrize("name,size", [("base-global", 64), ("resnet18-global", 64)])
def test_global_descriptor(name, size):
    m = build_model(name, input_size=size, feature_dim=12)
    assert m.is_global
    assert m(torch.rand(3, 3, size, size)).shape == (3, 12)


def test_configurable_grid_and_dim():
    m = build_model("base", feature_dim=4, grid=[10, 10])
    assert m(torch.rand(1, 3, 64, 64)).shape == (1, 4, 10, 10)
    mask = torch.zeros(1, 64, 64)
    mask[:, 20:40, 20:40] = 1
    assert grid_mask(mask, m.grid).shape == (1, 10, 10)


def test_normalisation_inside():
    m = build_model("base")
    x = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1).expand(1, 3, 64, 64)
    assert torch.allclose(m.normalize(x), torch.zeros_like(x))
    y = x + torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    assert torch.allclose(m.normalize(y), torch.ones_like(y))


def test_deterministic_and_batch_independent():
    torch.manual_seed(0)
    m = build_model("base").eval()
    x = torch.rand(4, 3, 64, 64)
    full = m(x)
    assert torch.allclose(full[1:2], m(x[1:2]), atol=1e-6)
    assert torch.isfinite(full).all()


@pytest.mark.parametrize("name,size", [("base", 64), ("resnet18", 32), ("base-global", 64)])
def test_gradients_reach_every_parameter(name, size):
    torch.manual_seed(0)
    m = build_model(name, input_size=size)
    m(torch.rand(2, 3, size, size)).square().mean().backward()
    for pname, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), pname
        assert p.grad.abs().sum() > 0, pname
