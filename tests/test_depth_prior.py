"""The mono-depth loss against a floater: a semi-transparent surfel in front of a correct surface.

With an exact prior the only thing wrong is the floater, so the loss's gradient must move it onto the
surface or fade it, and leave the surface alone. The per-pixel blended depth fails this: the blend of the
floater and the surface is too near, and pushing every surfel on the ray back (the correct surface too)
lowers the loss as well as fixing the floater does.
"""

import math

import pytest
import torch

from atlasgs_ns.model import losses
from atlasgs_ns.render import RasterizerConfig, rasterize_surfels
from atlasgs_ns.render.types import SurfelCamera

TORCH = RasterizerConfig(backend="torch")
CAMERA = SurfelCamera(torch.eye(4), torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), 64, 48)
TILT = math.radians(20)
SURFACE_QUAT = [math.cos(TILT / 2), 0.0, math.sin(TILT / 2), 0.0]  # a wall tilted about the camera's y axis


def _scene(floater_opacity: float):
    """(means, quats, scales, opacities): [0] a small floater at 1 m, [1] the surface at 2.5 m."""
    means = torch.tensor([[0.1, 0.0, 1.0], [0.0, 0.0, 2.5]], requires_grad=True)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0], SURFACE_QUAT])
    scales = torch.tensor([[0.04, 0.04], [4.0, 4.0]])
    opacities = torch.tensor([floater_opacity, 0.99], requires_grad=True)
    return means, quats, scales, opacities


def _render(means, quats, scales, opacities):
    colours = torch.full((means.shape[0], 3), 0.5)
    return rasterize_surfels(means, quats, scales, opacities, colours, CAMERA, config=TORCH, need_depth_moments=True)


@pytest.fixture(scope="module")
def exact_prior():
    """Exact depth of the surface alone, as an affine-invariant prior (scale 3, shift 1)."""
    means, quats, scales, opacities = _scene(0.0)
    with torch.no_grad():
        depth = _render(means[1:], quats[1:], scales[1:], opacities[1:]).depth
    return 3.0 * depth + 1.0, depth > 0


def _gradients(form: str, robust: bool, exact_prior):
    prior, valid = exact_prior
    means, quats, scales, opacities = _scene(0.6)
    out = _render(means, quats, scales, opacities)
    depth = out.depth_median if form == "median" else out.depth
    loss = losses.mono_depth_loss(
        depth, prior, valid, out.alpha > 0.5, form=form, robust_fit=robust, alpha=out.alpha,
        inverse_depth=out.inverse_depth, inverse_depth_square=out.inverse_depth_square,
    )
    loss.backward()
    opacity_grad = opacities.grad if opacities.grad is not None else torch.zeros(2)
    return means.grad[:, 2], opacity_grad


def test_the_scene_has_a_floater_on_a_few_pixels(exact_prior):
    prior, valid = exact_prior
    out = _render(*_scene(0.6))
    wrong = (out.depth - (prior - 1.0) / 3.0).abs() > 0.01
    assert 0.01 < float(wrong.float().mean()) < 0.1
    assert bool((out.alpha > 0.5).all())


def test_surfel_form_moves_or_fades_the_floater_and_leaves_the_surface(exact_prior):
    dz, dopacity = _gradients("surfel", True, exact_prior)
    assert dz[0] < 0  # gradient descent moves the floater back, towards the surface
    assert dopacity[0] > 0  # and fades it
    assert abs(float(dz[1])) < 1e-4 * abs(float(dz[0]))  # the correct surface does not move
    assert abs(float(dopacity[1])) < 1e-4 * abs(float(dopacity[0]))


@pytest.mark.parametrize("robust", [False, True])
def test_blended_form_moves_the_correct_surface(robust, exact_prior):
    """Today's form (and the same with a robust fit): the surface takes a large share of the correction."""
    dz, _ = _gradients("blended", robust, exact_prior)
    assert abs(float(dz[1])) > 0.2 * abs(float(dz[0]))


def test_a_plain_fit_lets_the_floater_shift_the_target_of_every_pixel(exact_prior):
    """Without the robust fit, the floater's pixels bias the per-image scale/shift, so even the surfel
    form then pulls the correct surface."""
    dz, _ = _gradients("surfel", False, exact_prior)
    assert abs(float(dz[1])) > 0.01 * abs(float(dz[0]))


def test_median_form_never_fades_the_floater(exact_prior):
    _, dopacity = _gradients("median", True, exact_prior)
    assert float(dopacity.abs().max()) == 0.0


def test_surfel_error_is_the_weighted_error_of_each_surfel():
    """Two layers at known depths with weights 0.3 and 0.6: the blended sums give sum_i w_i e_i^2 / alpha."""
    w = torch.tensor([0.3, 0.6])
    z = torch.tensor([1.0, 2.0])
    alpha = w.sum().reshape(1, 1, 1)
    inverse_depth = (w / z).sum().reshape(1, 1, 1)
    inverse_depth_square = (w / z**2).sum().reshape(1, 1, 1)
    target = torch.full((1, 1, 1), 1.0 / 2.0)
    expected = float((w * ((1.0 / z - 0.5) / 0.5) ** 2).sum() / w.sum())
    value = losses.surfel_depth_error(alpha, inverse_depth, inverse_depth_square, target)
    assert float(value) == pytest.approx(expected, rel=1e-6)


def _random_view(n: int = 300, seed: int = 0):
    from atlasgs_ns.render.types import SurfelCamera as Camera

    g = torch.Generator().manual_seed(seed)
    c, s = math.cos(0.3), math.sin(0.3)
    viewmat = torch.eye(4)
    viewmat[:3, :3] = torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    viewmat[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    camera = Camera(viewmat, torch.tensor([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]]), 80, 60)
    in_view = torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([0.0, 0.0, 3.0])
    means = (in_view - viewmat[:3, 3]) @ viewmat[:3, :3]  # world points that land in front of the camera
    quats = torch.randn(n, 4, generator=g)
    scales = 0.05 + 0.1 * torch.rand(n, 2, generator=g)
    opacities = 0.2 + 0.7 * torch.rand(n, generator=g)
    return means, quats, scales, opacities, camera


def test_depth_planes_blend_to_the_rasterizers_depth_sums(monkeypatch):
    """Without the edge-on fallback the planes are the rasterizer's own: their blends equal its
    sum_i w_i / z_i and sum_i w_i / z_i^2."""
    from atlasgs_ns.model import depth_planes
    from atlasgs_ns.render.projection import contract_inverse_depth_square, pixel_grid

    monkeypatch.setattr(depth_planes, "MIN_GRAZING_COS", 0.0)
    means, quats, scales, opacities, camera = _random_view()
    planes = depth_planes.surfel_inverse_depth_planes(means, quats, camera.viewmat, camera.K)
    features = torch.cat([torch.rand(means.shape[0], 3), planes], dim=-1)
    out = rasterize_surfels(means, quats, scales, opacities, features, camera, background=torch.zeros(12),
                            config=TORCH, need_depth_moments=True)
    pixels = pixel_grid(camera.height, camera.width, out.alpha)
    inverse_depth = (out.features[..., 3:6] * pixels).sum(-1, keepdim=True)
    square = contract_inverse_depth_square(out.features[..., 6:12], pixels)
    assert float((inverse_depth - out.inverse_depth).abs().max()) < 1e-4 * float(out.inverse_depth.abs().max())
    # float32: edge-on surfels have huge coefficients, contracted with x^2 up to 80^2
    assert float((square - out.inverse_depth_square).abs().max()) < 5e-3 * float(out.inverse_depth_square.abs().max())


def test_depth_planes_move_centres_along_normals_and_never_turn_surfels():
    from atlasgs_ns.model.depth_planes import surfel_inverse_depth_planes
    from atlasgs_ns.render.projection import quat_to_rotmat

    means, quats, _, _, camera = _random_view(50)
    means.requires_grad_(True)
    quats.requires_grad_(True)
    planes = surfel_inverse_depth_planes(means, quats, camera.viewmat, camera.K)
    planes.pow(2).sum().backward()
    assert quats.grad is None or float(quats.grad.abs().max()) == 0.0
    normals = quat_to_rotmat(quats.detach())[:, :, 2]
    in_camera = means.detach() @ camera.viewmat[:3, :3].T + camera.viewmat[:3, 3]
    cos = ((normals @ camera.viewmat[:3, :3].T) * in_camera).sum(-1).abs() / in_camera.norm(dim=-1)
    seen = cos > 0.2  # (edge-on surfels get the fronto-parallel plane instead)
    grad, n = means.grad[seen], normals[seen]
    along = (grad * n).sum(-1, keepdim=True) * n
    assert bool(seen.sum() > 20)
    assert float((grad - along).norm(dim=-1).max()) < 1e-4 * float(grad.norm(dim=-1).max())


def test_edge_on_surfels_get_the_plane_facing_the_camera():
    from atlasgs_ns.model.depth_planes import surfel_inverse_depth_planes

    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    centre = torch.tensor([[0.0, 0.0, 2.0]])
    edge_on = torch.tensor([[math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0]])  # normal along x: edge-on
    r = surfel_inverse_depth_planes(centre, edge_on, torch.eye(4), K)[0, :3]
    pixel = torch.tensor([40.0, 20.0, 1.0])
    assert float(r @ pixel) == pytest.approx(0.5, rel=1e-6)  # 1 / z of the fronto-parallel plane at 2 m


def _tilted_surfel_depth_gradients(orientation_grad: bool):
    """Depth-loss gradients (position, orientation) of one surfel tilted 10 deg against a wall whose exact
    depth is the prior."""
    from atlasgs_ns.model.depth_planes import surfel_inverse_depth_planes
    from atlasgs_ns.render.projection import pixel_grid

    prior, valid = _wall_prior()
    tilt = math.radians(10)
    means = torch.tensor([[0.0, 0.0, 2.45]], requires_grad=True)
    quats = torch.tensor([[math.cos(tilt / 2), math.sin(tilt / 2), 0.0, 0.0]], requires_grad=True)
    scales = torch.tensor([[3.0, 3.0]])
    opacities = torch.tensor([0.99])
    colours = torch.full((1, 3), 0.5)
    if orientation_grad:  # the rasterizer's own ray-splat depth
        out = rasterize_surfels(means, quats, scales, opacities, colours, CAMERA, config=TORCH)
        depth = out.depth
    else:  # what the model feeds the loss: the blended planes, orientation detached
        planes = surfel_inverse_depth_planes(means, quats, CAMERA.viewmat, CAMERA.K)
        out = rasterize_surfels(means, quats, scales, opacities, torch.cat([colours, planes], -1), CAMERA,
                                background=torch.zeros(12), config=TORCH)
        inverse = (out.features[..., 3:6] * pixel_grid(CAMERA.height, CAMERA.width, out.alpha)).sum(-1, keepdim=True)
        depth = out.alpha / inverse.clamp_min(1e-9)
        assert torch.allclose(depth, out.depth, rtol=1e-4)  # same depth, other gradient
    losses.mono_depth_loss(depth, prior, valid, out.alpha > 0.5, form="blended").backward()
    return means.grad[0], quats.grad


def _wall_prior():
    means, quats, scales, opacities = _scene(0.0)
    with torch.no_grad():
        depth = _render(means[1:], quats[1:], scales[1:], opacities[1:]).depth
    return 2.0 * depth + 0.5, depth > 0


def test_the_depth_loss_moves_surfels_instead_of_turning_them():
    """The mechanism behind the depth prior that hurt the mesh: through the rasterizer's ray-splat depth its
    gradient goes into the orientation (the depth far from a surfel's centre changes with its tilt much more
    than with its position). The model's planes keep the same depth and leave orientation to the normals."""
    dmean_raster, dquat_raster = _tilted_surfel_depth_gradients(orientation_grad=True)
    assert float(dquat_raster.norm()) > 10.0 * float(dmean_raster.norm())  # today's form turns the surfel
    dmean, dquat = _tilted_surfel_depth_gradients(orientation_grad=False)
    # what is left reaches the orientation through the blending weights only (here they cancel)
    assert dquat is None or float(dquat.norm()) < 1e-6 * float(dquat_raster.norm())
    assert torch.allclose(dmean, dmean_raster, rtol=1e-3, atol=1e-9)  # the same push on the position


def _plane_depth(distance: float, hw=(24, 32), focal: float = 30.0) -> torch.Tensor:
    """z-depth [H,W,1] of a tilted plane n . X = distance seen by a pinhole camera at the origin."""
    h, w = hw
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    rays = torch.stack([(u - w / 2) / focal, (v - h / 2) / focal, torch.ones_like(u)], -1)
    normal = torch.tensor([0.3, -0.2, 1.0]) / torch.tensor([0.3, -0.2, 1.0]).norm()
    return (distance / (rays @ normal))[..., None]


@pytest.mark.parametrize("prior_kind", ["depth", "disparity"])
def test_only_the_fixed_alignment_sees_a_wall_in_front_of_its_place(prior_kind):
    """The mechanism behind walls and ceilings rendered 10-20 cm in front of the truth with an exact prior: a
    plane moved along its normal scales its whole depth map by one factor, which a per-image scale fitted to
    the render absorbs (zero loss, no gradient); the image's alignment to the SfM depths, fixed before
    training, pulls the plane back."""
    true = _plane_depth(3.0)
    x = true if prior_kind == "depth" else 1.0 / true
    prior = 0.4 * x + 0.7  # affine-invariant: known only up to scale and shift
    fixed = torch.tensor([1 / 0.4, -0.7 / 0.4])  # what the SfM alignment finds for an exact prior
    valid = torch.ones_like(true, dtype=torch.bool)
    render = _plane_depth(2.8).requires_grad_(True)  # 20 cm in front

    def loss_and_grad(fit: str):
        render.grad = None
        loss = losses.mono_depth_loss(render, prior, valid, valid, prior_kind, fit=fit, fixed_scale_shift=fixed,
                                      fixed_usable=torch.tensor(True))
        loss.backward()
        return float(loss), render.grad.clone()

    for fit in ("prior_to_render", "render_to_prior"):
        loss, grad = loss_and_grad(fit)
        assert loss < 1e-8 and float(grad.abs().max()) < 1e-6
    loss, grad = loss_and_grad("sfm")
    assert loss > 1e-3
    assert bool((grad < 0).all())  # descent increases every pixel's depth: the wall moves back
    render_true = true.clone().requires_grad_(True)
    at_truth = losses.mono_depth_loss(render_true, prior, valid, valid, prior_kind, fit="sfm",
                                      fixed_scale_shift=fixed, fixed_usable=torch.tensor(True))
    assert float(at_truth) < 1e-10


def test_without_a_usable_alignment_the_fixed_fit_falls_back_to_the_per_step_fit():
    true, render = _plane_depth(3.0), _plane_depth(2.8)
    prior, valid = 0.4 * true + 0.7, torch.ones_like(true, dtype=torch.bool)
    wrong = torch.tensor([5.0, 1.0])
    unusable = losses.mono_depth_loss(render, prior, valid, valid, fit="sfm", fixed_scale_shift=wrong,
                                      fixed_usable=torch.tensor(False))
    per_step = losses.mono_depth_loss(render, prior, valid, valid, fit="prior_to_render")
    assert torch.allclose(unusable, per_step, atol=1e-10)
