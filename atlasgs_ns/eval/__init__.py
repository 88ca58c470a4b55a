"""Evaluation: mesh metrics (Acc, Comp, CD, Prec, Recall, F1) with visibility culling."""

from atlasgs_ns.eval.depth_render import PinholeCamera, render_depth
from atlasgs_ns.eval.mesh_metrics import evaluate_mesh, format_metrics_table

__all__ = ["PinholeCamera", "evaluate_mesh", "format_metrics_table", "render_depth"]
