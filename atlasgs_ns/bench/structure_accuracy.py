"""How close a trained atlasgs run's Atlanta structure is to a synthetic scene's truth (gt/planes.json).

    python -m atlasgs_ns.bench.structure_accuracy --load-config RUN/config.yml --scene SCENE [--output OUT.json]

Ground plane: the angle between the learned and the true up direction (gravity) and the floor height
error. Facade (wall) directions: the dominant horizontal wall normals of the trained surfels (the
estimator the model itself uses at re-initialisation), each with the angle to the nearest true wall
normal; with --mesh, also those of the exported mesh's vertical faces (same estimator, every face counted
as wall, the learned gravity). Everything in the original (sparse/0) frame.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float

from atlasgs_ns.eval.eval_structure import angle_deg
from atlasgs_ns.file_modes import replace_atomically


def compare_structure(gravity: Float[np.ndarray, "3"], floor_offset: float | None,
                      wall_normals: Float[np.ndarray, "K 3"], wall_shares: Float[np.ndarray, "K"],
                      truth: dict) -> dict:
    """Learned planes (original frame) against a gt/planes.json dict."""
    out = {"ground_angle_deg": angle_deg(gravity, truth["gravity"]),
           "floor_offset_error_m": None if floor_offset is None else abs(floor_offset - float(truth["floor_offset"]))}
    true_walls = np.asarray(truth.get("wall_normals", []), np.float64).reshape(-1, 3)
    walls = []
    for normal, share in zip(np.asarray(wall_normals).reshape(-1, 3), np.asarray(wall_shares).reshape(-1)):
        errors = [angle_deg(normal, t, sign_free=True) for t in true_walls]
        walls.append({"share": round(float(share), 4), "error_deg": min(errors) if errors else None,
                      "nearest_true": int(np.argmin(errors)) if errors else None})
    out["facades"] = walls
    found = [w["error_deg"] for w in walls if w["error_deg"] is not None]
    out["max_facade_error_deg"] = max(found) if found else None
    return out


@torch.no_grad()
def learned_structure(model, transform: torch.Tensor, scale: float) -> dict:
    """{"gravity", "floor_offset", "wall_normals" [K, 3], "wall_shares" [K]} of a trained AtlasGSModel, original frame."""
    from atlasgs_ns.atlanta.frames import directions_to_original, planes_to_original
    from atlasgs_ns.atlanta.wall_directions import estimate_wall_directions
    from atlasgs_ns.model.anchor_field import decode_surfels
    from atlasgs_ns.model.structure import surfel_normals_world

    planes = model.planes
    if not planes.gravity_ok:
        raise ValueError("the run has no valid ground plane estimate (structure off, or never initialised)")
    estimate = planes_to_original(planes.to_estimate(), transform, scale)
    surfels = decode_surfels(model.anchor_params, model.decoders, model.anchor_params["anchors"].mean(0))
    probs = torch.softmax(surfels.semantic_logits, dim=-1)
    walls = estimate_wall_directions(surfel_normals_world(surfels.quats).cpu(), probs.cpu(),
                                     planes.gravity.detach().cpu())
    normals = directions_to_original(walls.directions, transform) if len(walls.directions) else np.zeros((0, 3))
    return {"gravity": np.asarray(estimate.gravity, np.float64), "floor_offset": estimate.floor_offset,
            "wall_normals": normals, "wall_shares": np.asarray(walls.shares, np.float64)}


def mesh_wall_directions(mesh_path: Path, gravity: Float[np.ndarray, "3"]) -> tuple[np.ndarray, np.ndarray]:
    """(wall normals [K, 3], shares [K]) of a mesh's faces within 15 deg of vertical (one vote per face)."""
    from atlasgs_ns.atlanta.wall_directions import WALL, estimate_wall_directions
    from atlasgs_ns.fusion.mesh_io import read_mesh

    normals = read_mesh(mesh_path).face_normals()
    probs = np.zeros((len(normals), 4))
    probs[:, WALL] = 1.0
    walls = estimate_wall_directions(normals, probs, gravity)
    return walls.directions, walls.shares


def main() -> None:
    from nerfstudio.utils.eval_utils import eval_setup

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--load-config", type=Path, required=True)
    ap.add_argument("--scene", type=Path, required=True)
    ap.add_argument("--output", type=Path)
    ap.add_argument("--mesh", type=Path, help="also score the facade directions of this exported mesh")
    args = ap.parse_args()
    truth_path = args.scene / "gt" / "planes.json"
    if not truth_path.is_file():
        raise SystemExit(f"structure_accuracy: error: {truth_path}: not found (only synthetic scenes have it)")
    truth = json.loads(truth_path.read_text())
    _, pipeline, _, _ = eval_setup(args.load_config, test_mode="inference")
    meta = pipeline.datamanager.train_dataparser_outputs
    learned = learned_structure(pipeline.model, meta.dataparser_transform, float(meta.dataparser_scale))
    result = compare_structure(learned["gravity"], learned["floor_offset"], learned["wall_normals"],
                               learned["wall_shares"], truth)
    result.update({"gravity": learned["gravity"].tolist(), "floor_offset": learned["floor_offset"],
                   "wall_normals": learned["wall_normals"].tolist()})
    if args.mesh is not None:
        normals, shares = mesh_wall_directions(args.mesh, learned["gravity"])
        mesh = compare_structure(learned["gravity"], learned["floor_offset"], normals, shares, truth)
        result["mesh_facades"] = mesh["facades"]
        result["mesh_max_facade_error_deg"] = mesh["max_facade_error_deg"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.output is not None:
        replace_atomically(args.output, (text + "\n").encode("utf-8"))


if __name__ == "__main__":
    main()
