"""Rasterisation of normalised conics (eqs 18-19): dense reference vs culled fast path."""
import pytest
import torch
from torch.func import jacfwd

from torchconic.errors import TorchconicError
from torchconic.raster import RenderSettings, pixel_pairs, rasterize_culled, rasterize_dense

pytestmark = pytest.mark.usefixtures("backend")  # every test on the torch path and on the C kernel

H, W = 24, 32


def _conics(B=2, C=2, E=6, seed=0, dtype=torch.float64):
    """Random ellipses, some overlapping, some crossing the border, one invalid."""
    gen = torch.Generator().manual_seed(seed)
    center = torch.rand(B, C, E, 2, generator=gen, dtype=dtype) * torch.tensor([W + 8.0, H + 8.0], dtype=dtype) - 4
    axes = 2 + 8 * torch.rand(B, C, E, 2, generator=gen, dtype=dtype)
    angle = torch.rand(B, C, E, generator=gen, dtype=dtype) * 3.14
    rot = torch.stack([angle.cos(), -angle.sin(), angle.sin(), angle.cos()], -1).unflatten(-1, (2, 2))
    cov = rot @ torch.diag_embed(axes ** 2) @ rot.transpose(-1, -2)
    valid = torch.ones(B, C, E, dtype=torch.bool)
    valid[0, 0, 0] = False
    return center, torch.linalg.inv(cov), valid


@pytest.mark.parametrize("tau,edge,sat", [(0.0, 0.0, 1.0), (0.05, 0.0, 1.0), (0.0, 0.3, 1.0), (0.1, 0.2, 1.0),
                                          (0.0, 0.0, 0.4), (0.05, 0.2, 0.5)])
def test_culled_equals_dense(tau, edge, sat, dtype):
    center, precision, valid = _conics(dtype=dtype)
    dense = rasterize_dense(center, precision, valid, (H, W), RenderSettings(tau, edge, sat))
    culled = rasterize_culled(center, precision, valid, (H, W), RenderSettings(tau, edge, sat))
    assert culled.dtype == dtype and culled.shape == (2, 2, H, W)
    assert (culled - dense).abs().max() < (1e-12 if dtype == torch.float64 else 1e-5)
    assert culled.min() >= 0 and culled.max() <= 1


@pytest.mark.parametrize("tau,edge,sat", [(0.0, 0.0, 1.0), (0.05, 0.0, 1.0), (0.1, 0.2, 1.0), (0.05, 0.1, 0.5)])
def test_culled_derivatives_equal_dense(tau, edge, sat):
    center, precision, valid = _conics(seed=1)
    g = torch.randn(2, 2, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    grads = []
    for fn in (rasterize_dense, rasterize_culled):
        c, p = center.clone().requires_grad_(), precision.clone().requires_grad_()
        (fn(c, p, valid, (H, W), RenderSettings(tau, edge, sat)) * g).sum().backward()
        grads.append((c.grad, p.grad))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-10 * b.abs().max().item())
    jac = [jacfwd(lambda c, p: fn(c, p, valid, (H, W), RenderSettings(tau, edge, sat)), argnums=(0, 1))(center, precision)
           for fn in (rasterize_dense, rasterize_culled)]
    for a, b in zip(*jac):
        assert torch.allclose(a, b, atol=1e-10 * b.abs().max().item())


def test_gradcheck_soft_culled():
    center, precision, valid = _conics(B=1, C=1, E=3, seed=3)

    def f(c, p):
        return rasterize_culled(c, 0.5 * (p + p.transpose(-1, -2)), valid, (H, W), RenderSettings(tau=0.1))

    assert torch.autograd.gradcheck(f, (center.requires_grad_(), precision.requires_grad_()))
    assert torch.autograd.gradcheck(f, (center, precision), check_forward_ad=True, check_backward_ad=False,
                                    check_undefined_grad=False, check_batched_grad=False)


def test_pairs_cover_every_nonzero_pixel():
    center, precision, valid = _conics(seed=4)
    for edge in (0.0, 0.4):
        pairs = pixel_pairs(center, precision, valid, (H, W), edge)
        covered = torch.zeros(2 * 2 * H * W, dtype=torch.bool)
        covered[pairs.pixel] = True
        dense = rasterize_dense(center, precision, valid, (H, W), RenderSettings(edge_width=edge))
        assert not (dense.reshape(-1) > 0)[~covered].any()
        assert (pairs.u >= 0).all() and (pairs.u < W).all() and (pairs.v >= 0).all() and (pairs.v < H).all()
        # Culling really culls: far fewer pairs than pixels x conics.
        assert pairs.conic.numel() < 0.5 * valid.numel() * H * W


def test_hard_mode_is_max_of_clamped_fields_and_one_at_centre():
    center = torch.tensor([[[[10.0, 12.0], [20.0, 12.0]]]], dtype=torch.float64)
    precision = torch.eye(2, dtype=torch.float64).expand(1, 1, 2, 2, 2) / 36
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    img = rasterize_culled(center, precision, valid, (H, W))
    assert img[0, 0, 12, 10] == 1 and img[0, 0, 12, 20] == 1
    assert img[0, 0, 12, 15] == pytest.approx(1 - 25 / 36)
    assert img[0, 0, 12, 4] == 0 and img[0, 0, 0, 0] == 0  # on the contour / outside


def test_soft_equals_hard_where_one_conic_covers_and_converges():
    center, precision, valid = _conics(seed=5)
    hard = rasterize_dense(center, precision, valid, (H, W))
    E = valid.shape[2]
    per_conic = [rasterize_dense(center[:, :, e:e + 1], precision[:, :, e:e + 1], valid[:, :, e:e + 1], (H, W))
                 for e in range(E)]
    single = sum((a > 0).long() for a in per_conic) == 1
    errors = []
    for tau in (0.1, 0.05, 0.025, 0.0125):
        soft = rasterize_culled(center, precision, valid, (H, W), RenderSettings(tau))
        assert torch.allclose(soft[single], hard[single], atol=1e-14)
        assert soft.min() >= 0 and soft.max() <= 1
        errors.append((soft - hard).abs().max().item())
    # O(tau): halving tau at least roughly halves the worst error, and it is below tau.
    for big, small, tau in zip(errors, errors[1:], (0.1, 0.05, 0.025)):
        assert small < 0.75 * big
        assert big < tau


def test_no_valid_conics_gives_zero_image():
    center, precision, valid = _conics()
    img = rasterize_culled(center, precision, torch.zeros_like(valid), (H, W), RenderSettings(tau=0.1))
    assert (img == 0).all()


def test_saturation_flattens_the_top():
    center = torch.tensor([[[[16.0, 12.0]]]], dtype=torch.float64)
    precision = torch.eye(2, dtype=torch.float64).expand(1, 1, 1, 2, 2) / 64
    valid = torch.ones(1, 1, 1, dtype=torch.bool)
    paper = rasterize_culled(center, precision, valid, (H, W))
    flat = rasterize_culled(center, precision, valid, (H, W), RenderSettings(saturation=0.5))
    assert torch.equal(flat > 0, paper > 0)  # same support
    assert torch.allclose(flat, (paper / 0.5).clamp(max=1))
    assert (flat == 1).sum() > 40  # a flat top, not a single peak


@pytest.mark.parametrize("bad", [dict(tau=-1.0), dict(edge_width=1.0), dict(saturation=0.0), dict(saturation=1.5)])
def test_bad_options_raise(bad):
    with pytest.raises(TorchconicError, match=next(iter(bad))):
        RenderSettings(**bad)


@pytest.mark.parametrize("bad", [dict(tau="0.1"), dict(edge_width=True), dict(method="fast")])
def test_settings_refuse_non_numbers_and_unknown_methods(bad):
    with pytest.raises(TorchconicError, match=next(iter(bad))):
        RenderSettings(**bad)


def test_settings_are_frozen_and_hashable():
    settings = RenderSettings(tau=1)
    assert settings.tau == 1.0 and isinstance(settings.tau, float) and not settings.hard
    assert {settings: 1}[RenderSettings(tau=1.0)] == 1
    with pytest.raises(AttributeError):
        settings.tau = 0.0


@pytest.mark.parametrize("fn", [rasterize_dense, rasterize_culled])
def test_rasterizers_check_their_arguments(fn):
    center, precision, valid = _conics()
    with pytest.raises(TorchconicError, match="precision"):
        fn(center, precision[:1], valid, (H, W))
    with pytest.raises(TorchconicError, match="valid"):
        fn(center, precision, valid[..., :2], (H, W))
    with pytest.raises(TorchconicError, match="settings"):
        fn(center, precision, valid, (H, W), 0.1)
