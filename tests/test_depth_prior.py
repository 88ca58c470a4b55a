"""The depth-prior term: inverse-depth planes with the gradient of position only, and the fixed alignment."""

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


def _wall_prior():
    """Exact depth of a tilted wall at 2.5 m, as an affine-invariant prior (scale 2, shift 0.5)."""
    means = torch.tensor([[0.0, 0.0, 2.5]])
    quats = torch.tensor([SURFACE_QUAT])
    with torch.no_grad():
        depth = rasterize_surfels(means, quats, torch.tensor([[4.0, 4.0]]), torch.tensor([0.99]),
                                  torch.full((1, 3), 0.5), CAMERA, config=TORCH).depth
    return 2.0 * depth + 0.5, depth > 0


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
    sum_i w_i / z_i."""
    from atlasgs_ns.model import depth_planes
    from atlasgs_ns.render.projection import pixel_grid

    monkeypatch.setattr(depth_planes, "MIN_GRAZING_COS", 0.0)
    means, quats, scales, opacities, camera = _random_view()
    planes = depth_planes.surfel_inverse_depth_planes(means, quats, camera.viewmat, camera.K)
    features = torch.cat([torch.rand(means.shape[0], 3), planes], dim=-1)
    out = rasterize_surfels(means, quats, scales, opacities, features, camera,
                            background=torch.zeros(features.shape[1]), config=TORCH)
    pixels = pixel_grid(camera.height, camera.width, out.alpha)
    inverse_depth = (out.features[..., 3:6] * pixels).sum(-1, keepdim=True)
    assert float((inverse_depth - out.inverse_depth).abs().max()) < 1e-4 * float(out.inverse_depth.abs().max())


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


def _tilted_surfel_depth_gradients(through_rasterizer: bool):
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
    if through_rasterizer:  # the rasterizer's own ray-splat depth
        out = rasterize_surfels(means, quats, scales, opacities, colours, CAMERA, config=TORCH)
        depth = out.depth
    else:  # what the model feeds the loss: the blended planes, orientation detached
        planes = surfel_inverse_depth_planes(means, quats, CAMERA.viewmat, CAMERA.K)
        out = rasterize_surfels(means, quats, scales, opacities, torch.cat([colours, planes], -1), CAMERA,
                                background=torch.zeros(3 + planes.shape[1]), config=TORCH)
        inverse = (out.features[..., 3:6] * pixel_grid(CAMERA.height, CAMERA.width, out.alpha)).sum(-1, keepdim=True)
        depth = out.alpha / inverse.clamp_min(1e-9)
        assert torch.allclose(depth, out.depth, rtol=1e-4)  # same depth, other gradient
    losses.mono_depth_loss(depth, prior, valid, out.alpha > 0.5).backward()
    return means.grad[0], quats.grad


def test_the_depth_loss_moves_surfels_instead_of_turning_them():
    """The mechanism behind the depth prior that hurt the mesh: through the rasterizer's ray-splat depth its
    gradient goes into the orientation (the depth far from a surfel's centre changes with its tilt much more
    than with its position). The model's planes keep the same depth and leave orientation to the normals."""
    dmean_raster, dquat_raster = _tilted_surfel_depth_gradients(through_rasterizer=True)
    assert float(dquat_raster.norm()) > 10.0 * float(dmean_raster.norm())  # the rasterizer's depth turns it
    dmean, dquat = _tilted_surfel_depth_gradients(through_rasterizer=False)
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

    def loss_and_grad(**alignment):
        render.grad = None
        loss = losses.mono_depth_loss(render, prior, valid, valid, prior_kind, **alignment)
        loss.backward()
        return float(loss), render.grad.clone()

    loss, grad = loss_and_grad()  # scale and shift fitted to the render
    assert loss < 1e-8 and float(grad.abs().max()) < 1e-6
    loss, grad = loss_and_grad(fixed_scale_shift=fixed, fixed_usable=torch.tensor(True))
    assert loss > 1e-3
    assert bool((grad < 0).all())  # descent increases every pixel's depth: the wall moves back
    render_true = true.clone().requires_grad_(True)
    at_truth = losses.mono_depth_loss(render_true, prior, valid, valid, prior_kind,
                                      fixed_scale_shift=fixed, fixed_usable=torch.tensor(True))
    assert float(at_truth) < 1e-10


def test_without_a_usable_alignment_the_loss_falls_back_to_the_per_step_fit():
    true, render = _plane_depth(3.0), _plane_depth(2.8)
    prior, valid = 0.4 * true + 0.7, torch.ones_like(true, dtype=torch.bool)
    wrong = torch.tensor([5.0, 1.0])
    unusable = losses.mono_depth_loss(render, prior, valid, valid, fixed_scale_shift=wrong,
                                      fixed_usable=torch.tensor(False))
    per_step = losses.mono_depth_loss(render, prior, valid, valid)
    assert torch.allclose(unusable, per_step, atol=1e-10)
