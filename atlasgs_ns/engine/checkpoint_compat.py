"""Lets nerfstudio's checkpoints load under torch >= 2.6, where `torch.load` defaults to weights_only=True.

nerfstudio's exponential-decay schedulers compute learning rates with numpy, so optimizer and
scheduler states in every checkpoint hold numpy float64 scalars, which the weights-only unpickler
rejects ("Unsupported global: numpy.core.multiarray.scalar"). nerfstudio 1.1.5 calls torch.load without
weights_only, so trainer resume, ns-eval, ns-viewer and ns-render all fail on our runs. Allow-listing the
numpy scalar reconstructor and its dtypes (plain data, no code) fixes all of them; it runs when any
atlasgs_ns module is imported, which loading one of our configs always does.
"""

from __future__ import annotations

import numpy as np
import torch


def numpy_scalar_globals() -> list:
    # Checkpoints name the reconstructor by the path it was pickled under, which differs from its
    # __module__, so register it under both numpy 1.x and 2.x paths explicitly.
    try:
        reconstruct = np.core.multiarray.scalar  # numpy 1.x
    except AttributeError:  # numpy 2.x
        reconstruct = np._core.multiarray.scalar  # type: ignore[attr-defined]
    dtypes = [(reconstruct, "numpy.core.multiarray.scalar"), (reconstruct, "numpy._core.multiarray.scalar"), np.dtype]
    for name in ("Float64DType", "Float32DType", "Int64DType", "Int32DType", "BoolDType"):
        if hasattr(np, "dtypes") and hasattr(np.dtypes, name):
            dtypes.append(getattr(np.dtypes, name))
    return dtypes


def allow_numpy_scalars_in_checkpoints() -> None:
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is not None:  # torch < 2.4 has no weights-only allow-list (and does not default to it)
        add(numpy_scalar_globals())
