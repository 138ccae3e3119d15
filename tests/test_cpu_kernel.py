"""The C kernel of the CPU fast path against the torch path it mirrors."""
import pytest
import torch

import torchconic as tc
from torchconic import backend, cpu_kernel
from torchconic import jacobian as _jac
from torchconic.cameras import demo_cameras
from torchconic.projection import project_ellipsoid_twists
from torchconic.raster import pixel_pairs, rasterize_pairs
from torchconic.renderer import _camera_tensors

pytestmark = pytest.mark.skipif(not cpu_kernel.available(), reason="no C compiler: the torch path is used")

H, W = 60, 80


@pytest.fixture(scope="module")
def hand():
    return tc.HandModel.default()


def _scene(hand, dtype, batch=2, seed=0, cameras=3):
    cams = demo_cameras(cameras, (H, W), distance=420.0).to(dtype=dtype)
    gen = torch.Generator().manual_seed(seed)
    x = hand.rest_state(batch, dtype=torch.float64)
    x[:, 3:] += 0.3 * torch.randn(batch, 23, generator=gen, dtype=torch.float64)
    x[:, :3] += 8 * torch.randn(batch, 3, generator=gen, dtype=torch.float64)
    x = x.to(dtype)
    target = (tc.SilhouetteRenderer(hand, cams)(x + 0.03) > 0).to(dtype)
    return cams, x, target


def _torch_path(monkeypatch):
    monkeypatch.setattr(cpu_kernel, "available", lambda: False)


def test_disabled_block_restores_the_kernel():
    with backend.torch_only():
        with backend.torch_only():
            assert not cpu_kernel.available()
        assert not cpu_kernel.available()
    assert cpu_kernel.available()


def _tol(dtype):
    return 1e-5 if dtype == torch.float32 else 1e-11


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.3, 1.0), (0.0, 0.5), (0.2, 0.6)])
def test_raster_and_moments_equal_the_torch_path(hand, dtype, edge, sat):
    cams, x, target = _scene(hand, dtype)
    conics = tc.SilhouetteRenderer(hand, cams).conics(x)
    image, sums, cost = cpu_kernel.hard_raster(conics.center, conics.precision, conics.valid, (H, W), edge, sat,
                                               target)
    assert torch.equal(image, cpu_kernel.hard_raster(conics.center, conics.precision, conics.valid, (H, W), edge,
                                                     sat))
    pairs = pixel_pairs(conics.center, conics.precision, conics.valid, (H, W), edge)
    ref, coeff, d = rasterize_pairs(conics.center.reshape(-1, 2), conics.precision.reshape(-1, 2, 2), pairs,
                                    image.numel(), 0.0, edge, sat)
    assert torch.equal(image.reshape(-1), ref)  # same pixels, same winners, same arithmetic
    lin = _jac.Linearization(image, pairs, coeff, _jac.pixel_features(d), torch.zeros(sums.shape[0], 1, 5), 1)
    r = (target - image).reshape(-1)
    moments, g = _jac._winner_moments(lin, r[pairs.pixel], sums.shape[0])
    got_m, got_g = _jac.moments_from_sums(sums.to(dtype))
    assert ((got_m - moments).abs().max() / moments.abs().max()) < _tol(dtype)
    assert ((got_g - g).abs().max() / g.abs().max()) < _tol(dtype)
    assert torch.allclose(cost.to(dtype), (r * r).view(2, -1).sum(-1), rtol=_tol(dtype))


def test_invalid_and_invisible_conics(hand):
    cams = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 500.0], [0.0, 0.0, -500.0]]), torch.zeros(3), up=(0, 1, 0),
                              image_size=(H, W)).to(dtype=torch.float64)
    x = hand.rest_state(1, dtype=torch.float64)
    x[0, :3] = torch.tensor([0.0, 0.0, 480.0])  # in front of camera 1, around camera 0
    conics = tc.SilhouetteRenderer(hand, cams).conics(x)
    assert not conics.valid.all()
    image, sums, cost = cpu_kernel.hard_raster(conics.center, conics.precision, conics.valid, (H, W),
                                               target=torch.zeros(1, 2, H, W, dtype=torch.float64))
    pairs = pixel_pairs(conics.center, conics.precision, conics.valid, (H, W))
    ref = rasterize_pairs(conics.center.reshape(-1, 2), conics.precision.reshape(-1, 2, 2), pairs, image.numel(),
                          0.0, 0.0, need_coeff=False)[0]
    assert torch.equal(image.reshape(-1), ref) and torch.isfinite(sums).all() and torch.isfinite(cost).all()
    away = tc.Cameras.look_at(torch.tensor([[0.0, 0.0, 500.0]]), torch.tensor([0.0, 0.0, 1000.0]), up=(0, 1, 0),
                              image_size=(H, W)).to(dtype=torch.float64)
    conics = tc.SilhouetteRenderer(hand, away).conics(hand.rest_state(1, dtype=torch.float64))
    image, sums, cost = cpu_kernel.hard_raster(conics.center, conics.precision, conics.valid, (H, W),
                                               target=torch.ones(1, 1, H, W, dtype=torch.float64))
    assert (image == 0).all() and (sums == 0).all() and cost.item() == H * W


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_geometry_equals_the_torch_path(hand, dtype):
    cams, x, _ = _scene(hand, dtype, batch=3, seed=4)
    x[0, 3:] = hand.rest_state(1, dtype=dtype)[0, 3:]  # rest rotations: the series branch
    centers, shapes, twists = hand.ellipsoid_twists(x)
    c2, s2, t2 = cpu_kernel.hand_twists(hand, x)
    tol = _tol(dtype)
    assert (c2 - centers).abs().max() / centers.abs().max() < tol
    assert (s2 - shapes).abs().max() / shapes.abs().max() < tol
    assert (t2 - twists).abs().max() / twists.abs().max() < 10 * tol
    conics, (d_m, d_a) = project_ellipsoid_twists(centers, shapes, *_camera_tensors(cams, x))
    w = _jac.field_tangents(conics.precision, d_m, d_a)
    center, precision, valid, w2 = cpu_kernel.project_twists(centers, shapes, *_camera_tensors(cams, x))
    assert torch.equal(valid, conics.valid)
    assert (center - conics.center).abs().max() < 1e3 * tol
    assert (precision - conics.precision).abs().max() / conics.precision.abs().max() < tol
    assert (w2 - w).abs().max() / w.abs().max() < tol


@pytest.mark.parametrize("edge,sat", [(0.0, 1.0), (0.25, 0.5)])
def test_renderer_uses_the_kernel_and_agrees_with_the_torch_path(hand, monkeypatch, edge, sat):
    cams, x, target = _scene(hand, torch.float64, seed=2)
    renderer = tc.SilhouetteRenderer(hand, cams, edge_width=edge, saturation=sat)
    calls = []
    real = cpu_kernel.hard_raster
    monkeypatch.setattr(cpu_kernel, "hard_raster", lambda *a, **k: calls.append(1) or real(*a, **k))
    fast_image = renderer(x)
    fast = renderer.normal_equations(x, target)
    assert len(calls) == 2
    _torch_path(monkeypatch)
    assert (renderer(x) - fast_image).abs().max() < 1e-12
    for got, want in zip(fast, renderer.normal_equations(x, target)):
        assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * want.abs().max().item())
    assert len(calls) == 2


def test_derivatives_still_take_the_torch_path(hand):
    cams, x, _ = _scene(hand, torch.float64, batch=1)
    renderer = tc.SilhouetteRenderer(hand, cams, derivative="autograd")
    radii = hand.ellipsoid_local_shape.clone().requires_grad_()
    other = tc.HandModel.default()
    other.ellipsoid_local_shape = radii  # a buffer that wants gradients
    image = tc.SilhouetteRenderer(other, cams, derivative="autograd")(x)
    image.sum().backward()
    assert radii.grad is not None and radii.grad.abs().sum() > 0
    xg = x.clone().requires_grad_()
    renderer(xg).sum().backward()
    assert xg.grad.abs().sum() > 0


def test_fit_with_the_kernel_matches_the_torch_path(hand, monkeypatch):
    cams, x, target = _scene(hand, torch.float64, batch=1, seed=5)
    renderer = tc.SilhouetteRenderer(hand, cams)
    fast = tc.fit(renderer, target, x, max_iters=8, linearize_trials=True)
    _torch_path(monkeypatch)
    ref = tc.fit(renderer, target, x, max_iters=8, linearize_trials=True)
    assert torch.allclose(fast.state, ref.state, atol=1e-8) and torch.allclose(fast.cost, ref.cost)
    assert fast.iterations.item() == ref.iterations.item() and fast.cost < 0.7 * fast.history[0]


def test_disabled_or_missing_compiler_falls_back(monkeypatch, tmp_path, hand):
    monkeypatch.setattr(cpu_kernel, "_library", None)
    monkeypatch.setattr(cpu_kernel, "_failed", None)
    monkeypatch.setenv("TORCHCONIC_CPU_KERNEL", "0")
    assert cpu_kernel.available() is False
    monkeypatch.setattr(cpu_kernel, "_failed", None)
    monkeypatch.delenv("TORCHCONIC_CPU_KERNEL")
    monkeypatch.setenv("TORCHCONIC_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    assert cpu_kernel.available() is False and "no-such-compiler" in cpu_kernel._failed
    with pytest.raises(RuntimeError, match="not available"):
        cpu_kernel.hard_raster(torch.zeros(1, 1, 1, 2), torch.eye(2).expand(1, 1, 1, 2, 2), torch.ones(1, 1, 1,
                               dtype=torch.bool), (4, 4))
    cams, x, target = _scene(hand, torch.float64, batch=1)
    assert tc.SilhouetteRenderer(hand, cams).normal_equations(x, target)[0].shape == (1, 26, 26)  # torch path


def test_build_is_cached_by_source_hash(monkeypatch, tmp_path):
    monkeypatch.setattr(cpu_kernel, "_library", None)
    monkeypatch.setattr(cpu_kernel, "_failed", None)
    monkeypatch.setenv("TORCHCONIC_CACHE", str(tmp_path))
    assert cpu_kernel.available() is True
    built = list(tmp_path.glob("hard_raster_*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(cpu_kernel, "_library", None)
    assert cpu_kernel.available() is True and built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt


def test_another_hand_file_agrees_with_the_torch_path(monkeypatch):
    import json
    from importlib import resources

    spec = json.loads(resources.files("torchconic").joinpath("data/default_hand.json").read_text())
    spec.pop("dof", None)
    spec["bones"][2]["mobility"] = [1, 1, 1]  # more and fewer mobile entries than the default
    spec["bones"][7]["mobility"] = [0, 0, 0]
    spec["bones"][7].pop("limits", None)
    spec["bones"][2].pop("limits", None)
    spec["bones"][5]["rest_rotation"] = [0.1, -0.2, 0.05]
    spec["ellipsoids"][3]["rotation"] = [0.2, 0.1, -0.3]
    other = tc.HandModel(spec)
    assert other.num_dof != 26
    cams = demo_cameras(2, (H, W), distance=420.0).to(dtype=torch.float64)
    gen = torch.Generator().manual_seed(8)
    x = other.rest_state(2, dtype=torch.float64)
    x[:, 3:] += 0.3 * torch.randn(2, other.num_dof - 3, generator=gen, dtype=torch.float64)
    renderer = tc.SilhouetteRenderer(other, cams)
    target = (renderer(x + 0.02) > 0).to(torch.float64)
    fast = renderer.normal_equations(x, target)
    _torch_path(monkeypatch)
    for got, want in zip(fast, renderer.normal_equations(x, target)):
        assert torch.allclose(got, want, rtol=1e-9, atol=1e-9 * want.abs().max().item())


def test_non_cpu_tensors_are_refused():
    meta = torch.empty(1, 1, 1, 2, device="meta")
    with pytest.raises(ValueError, match="CPU tensors"):
        cpu_kernel.hard_raster(meta, torch.eye(2).expand(1, 1, 1, 2, 2), torch.ones(1, 1, 1, dtype=torch.bool),
                               (4, 4))
    assert not cpu_kernel.applies(meta)


def test_a_cache_others_can_write_is_not_used(monkeypatch, tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    monkeypatch.setattr(cpu_kernel, "_library", None)
    monkeypatch.setattr(cpu_kernel, "_failed", None)
    monkeypatch.setenv("TORCHCONIC_CACHE", str(shared))
    assert cpu_kernel.available() is True  # built in the next private folder instead
    assert not list(shared.glob("*.so"))
