"""The compiled training-step math (model.rasterizer.compile) computes what the eager functions compute,
forward and backward, compiles once for changing surfel counts, and is bypassed without gradients."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch._dynamo.utils import counters

from atlasgs_ns.model.anchor_field import decode_surfels, init_anchor_params
from atlasgs_ns.model.decoders import SurfelDecoders
from atlasgs_ns.model.structure import plane_offsets_total, structure_2d_total, structure_3d_total
from atlasgs_ns.render.compiled import compiled, maybe_compiled
from atlasgs_ns.render.gsplat_backend import main_pass_inputs
from atlasgs_ns.render.interface import finish_pixels

FIELDS = ("means", "quats", "scales", "opacities", "colors", "semantic_logits")


def _grads(params, loss):
    for p in params:
        p.grad = None
    loss.backward()
    return [p.grad.clone() for p in params]


@pytest.mark.slow  # torch.compile builds kernels
def test_compiled_decode_matches_eager_and_compiles_once_for_every_anchor_count():
    g = torch.Generator().manual_seed(0)
    decoders = SurfelDecoders(8, 8, 5, 16)
    graphs_before = None
    for count in (40, 73, 31):  # anchor refinement replaces the parameters with new, differently sized ones
        anchors = torch.rand(count, 3, generator=g) + torch.tensor([0.0, 0.0, 2.0])
        params = init_anchor_params(anchors, 0.05, 8, 8, offsets_per_anchor=5, seed=count)
        with torch.no_grad():
            params["offsets"].normal_(0.0, 1.0, generator=g)
            decoders.opacity[-1].bias.normal_(0.0, 1.0, generator=g)  # some surfels dropped
        selected = torch.rand(count, generator=g) > 0.3
        centre = torch.tensor([0.1, -0.2, 0.0])
        eager = decode_surfels(params, decoders, centre, selected)
        fused = decode_surfels(params, decoders, centre, selected, compiled=True)
        assert torch.equal(eager.slot_index, fused.slot_index) and torch.equal(eager.anchor_index, fused.anchor_index)
        for name in FIELDS:
            torch.testing.assert_close(getattr(fused, name), getattr(eager, name), rtol=1e-5, atol=1e-6)
        leaves = [params["offsets"], params["scaling"], params["geometry_features"], decoders.color[0].weight]

        def loss(s):
            return (s.means * 1.3).sum() + s.colors.square().sum() + s.scales.sum() + s.opacities.sum()

        for a, b in zip(_grads(leaves, loss(eager)), _grads(leaves, loss(fused))):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
        graphs = counters["stats"]["unique_graphs"]
        if graphs_before is not None:
            assert graphs == graphs_before, "a new anchor count recompiled the decoder"
        graphs_before = graphs


@pytest.mark.slow  # torch.compile builds kernels
def test_compiled_per_pixel_finish_matches_eager():
    g = torch.Generator().manual_seed(1)
    H, W = 12, 16
    alpha = torch.rand(H, W, 1, generator=g).requires_grad_()
    coeffs = (torch.rand(H, W, 3, generator=g) * torch.tensor([1e-3, 1e-3, 0.3])).requires_grad_()
    features = torch.rand(H, W, 3, generator=g).requires_grad_()
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    background = torch.tensor([0.2, 0.3, 0.4])
    eager = finish_pixels(alpha, coeffs, features, background, K, True)
    fused = compiled(finish_pixels, dynamic=False)(alpha, coeffs, features, background, K, True)
    for a, b in zip(eager, fused):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)

    def loss(out):
        rgb, depth, inv, normals = out
        return rgb.sum() + depth.square().sum() + inv.sum() + (normals * torch.tensor([0.3, -1.0, 2.0])).sum()

    for a, b in zip(_grads([alpha, coeffs, features], loss(eager)), _grads([alpha, coeffs, features], loss(fused))):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


@pytest.mark.slow  # torch.compile builds kernels
def test_compiled_main_pass_inputs_match_eager_with_merged_semantics():
    g = torch.Generator().manual_seed(2)
    for n in (50, 64):
        T = (torch.randn(n, 3, 3, generator=g) + 3 * torch.eye(3)).requires_grad_()
        densify = torch.zeros(n, 2, requires_grad=True)
        colors = torch.rand(n, 3, generator=g).requires_grad_()
        depths = (torch.rand(n, generator=g) + 1).requires_grad_()
        semantics = torch.softmax(torch.randn(n, 4, generator=g), -1).requires_grad_()
        eager = main_pass_inputs(T, densify, colors, depths, semantics)
        fused = compiled(main_pass_inputs, dynamic=True)(T, densify, colors, depths, semantics)
        assert fused[2].shape == eager[2].shape == (n, 16)  # 3 colours + 3 inverse depth + 4 semantic, padded
        for a, b in zip(eager, fused):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
        weights = torch.randn(n, 16, generator=g)
        leaves = [T, densify, colors, depths, semantics]
        for a, b in zip(_grads(leaves, (eager[2] * weights).sum() + eager[1].sum()),
                        _grads(leaves, (fused[2] * weights).sum() + fused[1].sum())):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)


def test_compiled_structure_terms_match_eager():
    g = torch.Generator().manual_seed(3)
    gravity_raw = torch.tensor([0.1, 0.05, 2.0], requires_grad=True)
    floor, ceiling = torch.tensor(0.3, requires_grad=True), torch.tensor(-2.4, requires_grad=True)
    means = torch.randn(90, 3, generator=g).requires_grad_()
    quats = torch.randn(90, 4, generator=g).requires_grad_()
    probs = torch.softmax(torch.randn(90, 4, generator=g), -1)
    for ceiling_offset in (ceiling, None):  # an invalid ceiling leaves its term out
        args = (gravity_raw, floor, ceiling_offset, means, quats, probs, 0.5)
        eager = structure_3d_total(*args)
        fused = compiled(structure_3d_total, dynamic=True)(*args)
        torch.testing.assert_close(fused, eager, rtol=1e-5, atol=1e-7)
        leaves = [gravity_raw, floor, means, quats]
        for a, b in zip(_grads(leaves, eager), _grads(leaves, fused)):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-7)
    R = torch.linalg.qr(torch.randn(3, 3, generator=g))[0]
    normals = F.normalize(torch.randn(10, 12, 3, generator=g), dim=-1).requires_grad_()
    pixel_probs = torch.rand(10, 12, 4, generator=g)
    eager = structure_2d_total(gravity_raw, R, normals, pixel_probs)
    fused = compiled(structure_2d_total, dynamic=False)(gravity_raw, R, normals, pixel_probs)
    torch.testing.assert_close(fused, eager, rtol=1e-5, atol=1e-7)
    for a, b in zip(_grads([gravity_raw, normals], eager), _grads([gravity_raw, normals], fused)):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-7)
    depth = (torch.rand(10, 12, 1, generator=g) + 1.0).requires_grad_()
    depth.data[0, :3] = 0.0  # no surface there
    viewmat = torch.eye(4)
    viewmat[:3, :3] = R
    K = torch.tensor([[20.0, 0, 6], [0, 20.0, 5], [0, 0, 1]])
    valid = torch.rand(10, 12, generator=g) > 0.2
    gravity_raw.grad = None
    for area in (True, False):
        args = (gravity_raw, floor, ceiling, depth, viewmat, K, pixel_probs, valid, 0.5, area)
        eager = plane_offsets_total(*args)
        fused = compiled(plane_offsets_total, dynamic=False)(*args)
        torch.testing.assert_close(fused, eager, rtol=1e-5, atol=1e-7)
        grads = _grads([floor, ceiling], fused)
        for a, b in zip(_grads([floor, ceiling], eager), grads):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-7)
        assert all(float(g_.abs()) > 0 for g_ in grads)
        assert gravity_raw.grad is None and depth.grad is None  # only the offsets learn from the render


def test_per_pixel_math_is_bypassed_without_gradients_and_per_surfel_math_is_not():
    assert maybe_compiled(finish_pixels, True, dynamic=False) is not finish_pixels
    with torch.no_grad():  # the viewer: any resolution, no compile per size
        assert maybe_compiled(finish_pixels, True, dynamic=False) is finish_pixels
        assert maybe_compiled(main_pass_inputs, True, dynamic=True) is not main_pass_inputs  # any surfel count
    assert maybe_compiled(finish_pixels, False, dynamic=False) is finish_pixels
    assert maybe_compiled(main_pass_inputs, False, dynamic=True) is main_pass_inputs


def test_compiled_frustum_selection_matches_eager():
    from atlasgs_ns.model.anchor_field import frustum_anchor_mask

    g = torch.Generator().manual_seed(4)
    viewmat, K = torch.eye(4), torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    for count in (200, 333):
        anchors = torch.randn(count, 3, generator=g) * 2 + torch.tensor([0.0, 0.0, 1.0])
        eager = frustum_anchor_mask(anchors, viewmat, K, 64, 48, near=0.01)
        fused = frustum_anchor_mask(anchors, viewmat, K, 64, 48, near=0.01, compiled=True)
        assert 0 < int(eager.sum()) < count and torch.equal(fused, eager)


@pytest.mark.slow  # torch.compile builds kernels
def test_compiled_model_step_math_matches_eager():
    """The per-surfel channels, the planes' per-pixel depth, the camera matrices and the torch backend's
    compositing inputs: compiled as in a training step, the values and gradients of the eager functions."""
    from atlasgs_ns.model.cameras import camera_matrices
    from atlasgs_ns.model.depth_planes import pixel_outputs, surfel_channels
    from atlasgs_ns.render.torch_backend import composite_inputs

    g = torch.Generator().manual_seed(5)
    n = 70
    colors, logits = torch.rand(n, 3, generator=g).requires_grad_(), torch.randn(n, 4, generator=g).requires_grad_()
    means = (torch.randn(n, 3, generator=g) + torch.tensor([0.0, 0.0, 4.0])).requires_grad_()
    quats = torch.randn(n, 4, generator=g).requires_grad_()
    viewmat, K = torch.eye(4), torch.tensor([[30.0, 0, 8], [0, 30.0, 6], [0, 0, 1]])
    for planes in (True, False):
        args = (colors, logits, means, quats, viewmat, K, planes)
        eager, fused = surfel_channels(*args), compiled(surfel_channels, dynamic=True)(*args)
        for a, b in zip(eager, fused):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
        leaves = [colors, logits, means] if planes else [colors, logits]
        weight = torch.randn(n, eager[0].shape[1], generator=g)
        for a, b in zip(_grads(leaves, (eager[0] * weight).sum() + eager[1][:, 1].sum()),
                        _grads(leaves, (fused[0] * weight).sum() + fused[1][:, 1].sum())):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
    features = torch.rand(12, 16, 6, generator=g).requires_grad_()
    alpha = torch.rand(12, 16, 1, generator=g).requires_grad_()
    eager, fused = pixel_outputs(features, alpha, True), compiled(pixel_outputs, dynamic=False)(features, alpha, True)
    for a, b in zip(eager, fused):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    for a, b in zip(_grads([features, alpha], eager[1].sum() + eager[0].sum()),
                    _grads([features, alpha], fused[1].sum() + fused[0].sum())):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    c2w = torch.cat([torch.linalg.qr(torch.randn(3, 3, generator=g))[0], torch.rand(3, 1, generator=g)], 1)[None]
    focal = [torch.tensor([[v]]) for v in (30.0, 31.0, 8.0, 6.0)]
    for a, b in zip(camera_matrices(c2w, *focal), compiled(camera_matrices, dynamic=False)(c2w, *focal)):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    T = (torch.randn(n, 3, 3, generator=g) + 3 * torch.eye(3)).requires_grad_()
    densify = torch.zeros(n, 2, requires_grad=True)
    normals = F.normalize(torch.randn(n, 3, generator=g), dim=-1)
    eager = composite_inputs(T, densify, colors, normals)
    fused = compiled(composite_inputs, dynamic=True)(T, densify, colors, normals)
    for a, b in zip(eager, fused):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    weight = torch.randn(*eager[2].shape, generator=g)
    for a, b in zip(_grads([T, densify, colors], (eager[2] * weight).sum()),
                    _grads([T, densify, colors], (fused[2] * weight).sum())):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
