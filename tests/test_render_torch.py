"""CPU tests of the surfel rasterizer (torch backend, shared math, gsplat-backend helpers)."""

import math

import pytest
import torch

from atlasgs_ns.render import RasterizerConfig, SurfelCamera, rasterize_surfels
from atlasgs_ns.render.gsplat_backend import ids_from_median_channel, pack_channels, supported_channel_count
from atlasgs_ns.render.projection import homography_and_inverse_depth, project_surfels, quat_to_rotmat

TORCH = RasterizerConfig(backend="torch")

F = 100.0


def camera(w=48, h=32, viewmat=None, dtype=torch.float32):
    K = torch.tensor([[F, 0, w / 2], [0, F, h / 2], [0, 0, 1.0]], dtype=dtype)
    return SurfelCamera(torch.eye(4, dtype=dtype) if viewmat is None else viewmat, K, w, h)


def one(mean, quat=(1.0, 0, 0, 0), scale=(0.2, 0.2), opacity=0.8, feat=(1.0, 0.5, 0.25), dtype=torch.float32):
    t = lambda x: torch.tensor([x], dtype=dtype)
    return t(mean), t(quat), t(scale), torch.tensor([opacity], dtype=dtype), t(feat)


def test_facing_surfel_exact_depth_alpha_normal():
    cam = camera()
    out = rasterize_surfels(*one((0.0, 0.0, 2.0)), cam, config=TORCH)
    # pixel (24, 16) has centre (24.5, 16.5): 0.5 px off the splat centre.
    u = 0.5 / F * 2.0 / 0.2
    assert out.alpha[16, 24, 0].item() == pytest.approx(0.8 * math.exp(-0.5 * 2 * u * u), rel=1e-5)
    assert out.depth[16, 24, 0].item() == pytest.approx(2.0, rel=1e-6)
    assert out.depth_median[16, 24, 0].item() == pytest.approx(2.0, rel=1e-6)
    a = out.alpha[16, 24, 0].item()
    assert out.normals[16, 24].tolist() == pytest.approx([0.0, 0.0, -a], abs=1e-6)
    assert out.normals_from_depth[16, 24].tolist() == pytest.approx([0.0, 0.0, -1.0], abs=1e-5)
    assert out.features[16, 24].tolist() == pytest.approx([a, 0.5 * a, 0.25 * a], rel=1e-5)
    assert out.distortion.abs().max().item() < 1e-7
    assert out.radii.tolist()[0] > 0 and out.visible.all()
    # far from the splat nothing is rendered and the background shows
    bg = torch.tensor([0.1, 0.2, 0.3])
    out = rasterize_surfels(*one((0.0, 0.0, 2.0), scale=(0.01, 0.01)), cam, background=bg, config=TORCH)
    assert out.alpha[0, 0, 0].item() == 0 and out.features[0, 0].tolist() == pytest.approx(bg.tolist())


def test_two_surfels_composite_front_to_back():
    cam = camera()
    m = torch.tensor([[0.0, 0, 3.0], [0.0, 0, 2.0]])  # listed back first
    q = torch.tensor([[1.0, 0, 0, 0]] * 2)
    s = torch.full((2, 2), 0.5)
    o = torch.tensor([0.6, 0.7])
    f = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    out = rasterize_surfels(m, q, s, o, f, cam, config=TORCH)
    p = out.features[16, 24]
    a_back = 0.6 * math.exp(-0.5 * 2 * (0.5 / F * 3.0 / 0.5) ** 2)
    a_front = 0.7 * math.exp(-0.5 * 2 * (0.5 / F * 2.0 / 0.5) ** 2)
    assert p[1].item() == pytest.approx(a_front, rel=1e-5)
    assert p[0].item() == pytest.approx(a_back * (1 - a_front), rel=1e-5)
    assert out.alpha[16, 24, 0].item() == pytest.approx(a_front + a_back * (1 - a_front), rel=1e-5)
    w_f, w_b = a_front, a_back * (1 - a_front)
    # harmonic expected depth; T after the front surfel is 0.3 < 0.5, so the median is the front one
    assert out.depth[16, 24, 0].item() == pytest.approx((w_f + w_b) / (w_f / 2 + w_b / 3), rel=1e-5)
    assert out.depth_median[16, 24, 0].item() == pytest.approx(2.0, rel=1e-5)
    assert out.distortion[16, 24, 0].item() == pytest.approx(2 * w_f * w_b * 1.0, rel=1e-4)


def test_tilted_surfel_intersection_depth_and_normal():
    cam = camera(64, 64)
    ang = math.radians(40)
    quat = (math.cos(ang / 2), math.sin(ang / 2), 0.0, 0.0)  # rotate about x: normal tilts in y-z
    out = rasterize_surfels(*one((0.0, 0.0, 2.0), quat=quat, scale=(0.4, 0.4), opacity=0.9), cam, config=TORCH)
    n = quat_to_rotmat(torch.tensor([quat]))[0, :, 2]
    n = -n if (n * torch.tensor([0.0, 0, 2])).sum() > 0 else n
    for y in (24, 32, 40):
        ray = torch.tensor([(32.5 - 32) / F, (y + 0.5 - 32) / F, 1.0])
        z = (n @ torch.tensor([0.0, 0, 2.0])) / (n @ ray)
        assert out.depth[y, 32, 0].item() == pytest.approx(z.item(), rel=1e-5)
        assert out.depth_median[y, 32, 0].item() == pytest.approx(z.item(), rel=1e-5)
        a = out.alpha[y, 32, 0]
        assert (out.normals[y, 32] / a).tolist() == pytest.approx(n.tolist(), abs=1e-5)
        assert out.normals_from_depth[y, 32].tolist() == pytest.approx(n.tolist(), abs=1e-3)


def test_gradcheck_float64_tiny_scene():
    torch.manual_seed(0)
    d = torch.float64
    cam = camera(20, 16, dtype=d)
    n = 3
    means = torch.tensor([[0.0, 0.0, 2.0], [0.05, -0.03, 2.4], [-0.06, 0.02, 2.8]], dtype=d)
    quats = torch.randn(n, 4, dtype=d) * 0.2 + torch.tensor([1.0, 0, 0, 0], dtype=d)
    scales = torch.tensor([[0.06, 0.05], [0.07, 0.04], [0.05, 0.06]], dtype=d)
    opac = torch.tensor([0.6, 0.5, 0.7], dtype=d)
    feats = torch.rand(n, 2, dtype=d)
    det = torch.rand(n, 2, dtype=d)
    wts = {k: torch.rand(16, 20, c, dtype=d) for k, c in
           [("features", 2), ("alpha", 1), ("depth", 1), ("depth_median", 1), ("normals", 3),
            ("normals_from_depth", 3), ("distortion", 1)]}

    def f(m, q, s, o, c, e):
        out = rasterize_surfels(m, q, s, o, c, cam, detached_features=e, config=TORCH)
        return sum((getattr(out, k) * w).sum() for k, w in wts.items())

    inputs = [x.clone().requires_grad_(True) for x in (means, quats, scales, opac, feats, det)]
    # (detached_features are left out of the sum: their forward depends on geometry by design, their
    # gradient does not, which finite differences cannot agree with)
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
    # detached weights: the detached features do not pull on the geometry
    out = rasterize_surfels(*inputs[:5], cam, detached_features=inputs[5], config=TORCH)
    g = torch.autograd.grad(out.detached_features.sum(), inputs[:4], allow_unused=True)
    assert all(x is None or x.abs().max() == 0 for x in g)
    assert torch.autograd.grad(out.detached_features.sum(), inputs[5])[0].abs().sum() > 0


def test_moving_camera_and_scene_together_is_invariant():
    torch.manual_seed(1)
    n = 40
    means = torch.randn(n, 3) * torch.tensor([0.3, 0.2, 0.3]) + torch.tensor([0.0, 0, 3.0])
    quats, scales = torch.randn(n, 4), torch.rand(n, 2) * 0.08 + 0.02
    opac, feats = torch.rand(n) * 0.8 + 0.1, torch.rand(n, 3)
    ref = rasterize_surfels(means, quats, scales, opac, feats, camera(), config=TORCH)
    R = quat_to_rotmat(torch.tensor([[0.9, 0.2, -0.3, 0.1]]))[0]
    t = torch.tensor([0.5, -1.0, 2.0])
    means_w = means @ R.T + t  # world = R cam + t
    q_R = torch.tensor([0.9, 0.2, -0.3, 0.1]) / torch.tensor([0.9, 0.2, -0.3, 0.1]).norm()

    def qmul(a, b):
        w1, x1, y1, z1 = a.unbind(-1)
        w2, x2, y2, z2 = b.unbind(-1)
        return torch.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)

    quats_w = qmul(q_R.expand(n, 4), quats / quats.norm(dim=-1, keepdim=True))
    V = torch.eye(4)
    V[:3, :3], V[:3, 3] = R.T, -R.T @ t
    moved = rasterize_surfels(means_w, quats_w, scales, opac, feats, camera(viewmat=V), config=TORCH)
    for k in ["features", "alpha", "depth", "depth_median", "normals", "distortion"]:
        assert torch.allclose(getattr(moved, k), getattr(ref, k), atol=2e-4, rtol=1e-3), k
    assert torch.equal(moved.radii, ref.radii)
    assert torch.allclose(moved.normals_world(camera(viewmat=V)) @ R, ref.normals, atol=2e-4)


def test_projection_matches_gsplat_torch_reference():
    from gsplat.cuda._torch_impl_2dgs import _fully_fused_projection_2dgs

    torch.manual_seed(2)
    n = 50
    means = torch.randn(n, 3) * 0.5 + torch.tensor([0.0, 0, 3.0])
    quats, scales = torch.randn(n, 4), torch.rand(n, 2) * 0.1 + 0.01
    cam = camera(64, 48)
    p = project_surfels(means, quats, scales, cam.viewmat, cam.K, 64, 48, 0.01, 1e10)
    radii, means2d, depths, M, normals = _fully_fused_projection_2dgs(
        means, quats, torch.cat([scales, torch.ones(n, 1)], -1), cam.viewmat[None], cam.K[None], 64, 48)
    assert torch.allclose(p.means2d, means2d[0], atol=1e-3)
    assert torch.allclose(p.depths, depths[0])
    assert torch.allclose(p.normals, normals[0], atol=1e-6)
    assert torch.equal(p.radii, radii[0])
    # the reference stores T transposed; gsplat's CUDA kernel stores rows, as we do
    assert torch.allclose(p.ray_transforms, M[0].transpose(-1, -2), atol=1e-4)
    _, r = homography_and_inverse_depth(p.ray_transforms)
    centre = torch.cat([means2d[0], torch.ones(n, 1)], -1)
    # the AABB centre is not the projected centre, but the projected centre lies on the plane
    c = p.ray_transforms[:, :, 2]
    assert torch.allclose((r * (c / c[:, 2:])).sum(-1), 1 / p.depths, rtol=1e-4)
    assert centre.shape == (n, 3)


def test_normals_from_depth_match_gsplat_utils():
    from gsplat.utils import depth_to_normal

    from atlasgs_ns.render.depth_normals import normals_from_depth

    ys, xs = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    depth = (2.0 + 0.01 * xs + 0.02 * ys + 0.001 * xs * ys)[..., None]
    cam = camera(32, 24)
    ref = depth_to_normal(depth[None], torch.eye(4)[None], cam.K[None])[0]
    got = normals_from_depth(depth, cam.K)
    assert torch.allclose(got, ref, atol=1e-5)
    assert got[5, 5, 2] < 0  # faces the camera


def test_gsplat_channel_packing_keeps_depth_last():
    assert [supported_channel_count(n) for n in (1, 3, 5, 9, 33)] == [1, 3, 8, 16, 64]
    colors, depth = torch.rand(7, 5), torch.rand(7)
    packed = pack_channels(colors, depth)
    assert packed.shape == (7, 8)
    assert torch.equal(packed[:, :5], colors) and torch.equal(packed[:, -1], depth)
    assert torch.equal(packed[:, 5:7], torch.zeros(7, 2))
    assert pack_channels(torch.rand(2, 3)).shape == (2, 3)
    with pytest.raises(ValueError, match="512"):
        supported_channel_count(600)
    assert ids_from_median_channel(torch.tensor([[[0.0], [1.0], [42.0]]])).tolist() == [[-1, 0, 41]]


def test_bad_input_errors():
    cam = camera()
    m, q, s, o, f = one((0.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="scales must be"):
        rasterize_surfels(m, q, torch.ones(1, 3), o, f, cam)
    with pytest.raises(ValueError, match="background must be"):
        rasterize_surfels(m, q, s, o, f, cam, background=torch.zeros(2))
    with pytest.raises(ValueError, match="needs CUDA"):
        rasterize_surfels(m, q, s, o, f, cam, config=RasterizerConfig(backend="gsplat"))
    with pytest.raises(ValueError, match="unknown backend"):
        rasterize_surfels(m, q, s, o, f, cam, config=RasterizerConfig(backend="cuda"))


def test_densification_gradient_and_cheap_outputs():
    cam = camera()
    m, q, s, o, f = (x.requires_grad_(True) for x in one((0.01, 0.0, 2.0)))
    out = rasterize_surfels(m, q, s, o, f, cam, config=TORCH, need_normals_from_depth=False,
                            need_distortion=False, need_median=False)
    assert out.normals_from_depth is None and out.distortion is None
    assert out.depth_median.abs().max() == 0
    # pulling the splat to the left image half gives a negative x gradient of the centre
    ys, xs = torch.meshgrid(torch.arange(32.0), torch.arange(48.0), indexing="ij")
    (out.alpha[..., 0] * (xs < 24)).sum().backward()
    g = out.means2d.grad
    assert g.shape == (1, 2) and g[0, 0] < 0


# ---- custom-autograd compositor (torch_composite.py) against the plain-autograd reference ----

MAPS = ["features", "alpha", "depth", "depth_median", "normals", "normals_from_depth", "distortion",
        "detached_features"]


def random_surfels(n, w, h, seed, dtype, size=1.0):
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * w
    z = 2.0 + 2.0 * torch.rand(n, generator=g, dtype=dtype)
    xy = (torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * z[:, None] * torch.tensor([w / f, h / f], dtype=dtype)
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]], dtype=dtype)
    leaves = [torch.cat([xy, z[:, None]], 1), torch.randn(n, 4, generator=g, dtype=dtype),
              size * (0.03 + 0.1 * torch.rand(n, 2, generator=g, dtype=dtype)), 0.2 + 0.75 * torch.rand(n, generator=g, dtype=dtype),
              torch.rand(n, 3, generator=g, dtype=dtype), torch.rand(n, 2, generator=g, dtype=dtype)]
    return leaves, SurfelCamera(torch.eye(4, dtype=dtype), K, w, h)


def render_and_grads(leaves, cam, output, weight, **opts):
    x = [t.clone().requires_grad_(True) for t in leaves]
    out = rasterize_surfels(*x[:5], cam, detached_features=x[5], config=RasterizerConfig(backend="torch", **opts))
    (getattr(out, output) * weight).sum().backward()
    grads = [t.grad if t.grad is not None else torch.zeros_like(t) for t in x + [out.means2d]]
    return {k: getattr(out, k).detach() for k in MAPS}, grads


@pytest.mark.parametrize("opts", [dict(chunk=8, max_pairs=3000), dict(chunk=64)])
def test_fused_backward_matches_autograd_reference_for_every_output(opts):
    # ~50 surfels, float64: several chunks per tile (chunk=8), tiles split into groups (max_pairs)
    leaves, cam = random_surfels(50, 40, 30, seed=3, dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    for output in MAPS:
        channels = 3 if output.startswith("normals") else {"features": 3, "detached_features": 2}.get(output, 1)
        weight = torch.rand(30, 40, channels, generator=g, dtype=torch.float64)
        ref_maps, ref = render_and_grads(leaves, cam, output, weight, composite="autograd", chunk=opts["chunk"])
        got_maps, got = render_and_grads(leaves, cam, output, weight, composite="fused", **opts)
        for k in MAPS:
            assert torch.allclose(got_maps[k], ref_maps[k], rtol=1e-10, atol=1e-12), (output, k)
        assert ref_maps["alpha"].max() > 0.9  # overlapping surfels: the suffix terms are exercised
        for name, a, b in zip(["means", "quats", "scales", "opacities", "features", "detached", "means2d"], got, ref):
            assert torch.allclose(a, b, rtol=1e-8, atol=1e-10), (output, name, (a - b).abs().max().item())
        if output != "detached_features":
            assert got[0].abs().max() > 0, output  # geometry gradient is really there
        else:
            assert all(t.abs().max() == 0 for t in got[:4]) and got[5].abs().max() > 0


def test_fused_float32_dense_scene_close_to_reference():
    # the lead's test resolution with a dense scene: pixels terminate (T < 1e-4) inside the lists
    leaves, cam = random_surfels(2000, 64, 48, seed=5, dtype=torch.float32, size=2.5)
    weight = torch.rand(48, 64, 3, generator=torch.Generator().manual_seed(6))
    ref_maps, ref = render_and_grads(leaves, cam, "normals", weight, composite="autograd")
    got_maps, got = render_and_grads(leaves, cam, "normals", weight)
    assert (ref_maps["alpha"] > 0.999).float().mean() > 0.5  # T near the 1e-4 stop
    for k in MAPS:
        # float32 summation order; normals_from_depth differentiates depth, which divides by alpha
        assert torch.allclose(got_maps[k], ref_maps[k], rtol=1e-3, atol=1e-4), k
    assert torch.equal(got_maps["depth_median"] > 0, ref_maps["depth_median"] > 0)
    for a, b in zip(got[:4] + got[6:], ref[:4] + ref[6:]):  # a normals loss: no feature gradients
        assert ((a - b).norm() / b.norm()).item() < 1e-4
    assert got[4].abs().max() == 0 and got[5].abs().max() == 0


def test_fused_results_do_not_depend_on_chunking():
    leaves, cam = random_surfels(300, 48, 40, seed=7, dtype=torch.float64)
    weight = torch.rand(40, 48, 1, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    base_maps, base = render_and_grads(leaves, cam, "distortion", weight)
    for opts in [dict(chunk=5), dict(chunk=300, max_pairs=1), dict(chunk=16, max_pairs=5000)]:
        maps, grads = render_and_grads(leaves, cam, "distortion", weight, **opts)
        for k in MAPS:
            assert torch.allclose(maps[k], base_maps[k], rtol=1e-10, atol=1e-12), (opts, k)
        for a, b in zip(grads, base):
            assert torch.allclose(a, b, rtol=1e-8, atol=1e-10), opts


def test_torch_backend_option_errors():
    m, q, s, o, f = one((0.0, 0.0, 2.0))
    with pytest.raises(ValueError, match="unknown composite"):
        rasterize_surfels(m, q, s, o, f, camera(), config=RasterizerConfig(backend="torch", composite="dense"))
    with pytest.raises(ValueError, match="chunk and max_pairs must be >= 1"):
        rasterize_surfels(m, q, s, o, f, camera(), config=RasterizerConfig(backend="torch", chunk=0))
