"""Monocular priors for the scene contract: Depth Anything V2 depth, normals (estimator or derived from
depth) and Mask2Former semantics mapped to wall / floor / ceiling / other (`atlasgs-priors`).

transformers is imported only when a model is loaded, so the class mapping and the geometry work
without it.
"""

from atlasgs_ns.priors.class_mapping import class_to_group, group_of_label, group_probabilities
from atlasgs_ns.priors.pipeline import PriorsConfig, TaskResult, compute_priors

__all__ = ["PriorsConfig", "TaskResult", "class_to_group", "compute_priors", "group_of_label", "group_probabilities"]
