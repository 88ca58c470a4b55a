"""Growing and shrinking parameters in place while keeping their Adam state consistent.

nerfstudio keeps one torch optimizer per parameter group, each holding a single parameter. When the
anchor set changes, the parameter is replaced and its Adam moments are extended with zeros (new rows)
or indexed (kept rows).
"""

from __future__ import annotations

from typing import Callable, Dict

import torch
from torch import Tensor


def _replace_in_optimizer(optimizer: torch.optim.Optimizer, old: Tensor, new: torch.nn.Parameter,
                          edit_state: Callable[[Tensor], Tensor]) -> None:
    for group in optimizer.param_groups:
        for i, param in enumerate(group["params"]):
            if param is not old:
                continue
            state = optimizer.state.pop(param, None)
            group["params"][i] = new
            if state is not None:
                optimizer.state[new] = {
                    key: (edit_state(value) if isinstance(value, Tensor) and value.shape == old.shape else value)
                    for key, value in state.items()
                }
            return


def edit_rows(params: torch.nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer],
              edit_param: Callable[[Tensor], Tensor], edit_state: Callable[[Tensor], Tensor]) -> None:
    """Applies a row edit (same for every tensor, dim 0 = anchors) to params and their optimizer state."""
    for name in list(params.keys()):
        old = params[name]
        new = torch.nn.Parameter(edit_param(old.data), requires_grad=old.requires_grad)
        params[name] = new
        if name in optimizers:
            _replace_in_optimizer(optimizers[name], old, new, edit_state)


def keep_rows(params: torch.nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer], keep: Tensor) -> None:
    """Keeps rows where `keep` [A] is True."""
    edit_rows(params, optimizers, lambda t: t[keep], lambda s: s[keep])


def append_rows(params: torch.nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer],
                new_rows: Dict[str, Tensor]) -> None:
    """Appends `new_rows[name]` [B, ...] to each parameter; Adam moments of new rows start at zero."""
    for name in list(params.keys()):
        old = params[name]
        rows = new_rows[name].to(old.device, old.dtype)
        new = torch.nn.Parameter(torch.cat([old.data, rows], 0), requires_grad=old.requires_grad)
        params[name] = new
        if name in optimizers:
            pad = lambda s, n=rows.shape[0]: torch.cat([s, s.new_zeros((n,) + s.shape[1:])], 0)
            _replace_in_optimizer(optimizers[name], old, new, pad)


def sync_optimizer_params(params: torch.nn.ParameterDict, optimizers: Dict[str, torch.optim.Optimizer]) -> None:
    """Points each optimizer at the current parameter object of the same name.

    After a resume, nerfstudio builds the optimizers before the model's load_state_dict replaces the
    (resized) parameters, and loads the optimizer state onto the stale objects. The state tensors
    already have the checkpoint's sizes, so they move over unchanged.
    """
    for name, optimizer in optimizers.items():
        if name not in params:
            continue
        current = params[name]
        for group in optimizer.param_groups:
            for i, param in enumerate(group["params"]):
                if param is current:
                    continue
                state = optimizer.state.pop(param, None)
                group["params"][i] = current
                if state is not None and all(
                    not isinstance(v, Tensor) or v.dim() == 0 or v.shape == current.shape for v in state.values()
                ):
                    optimizer.state[current] = state
