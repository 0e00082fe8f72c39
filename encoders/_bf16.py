"""bf16 inference of frozen encoders: Linear layers with bf16 weights, prepacked for oneDNN on CPU.

Autocast re-casts every weight and every Linear input on each call (≈ 22% of a ViT-B bf16 forward
in the profile was ``aten::copy_``) and runs GELU as a separate pass. For a frozen encoder the
weights never change, so :func:`convert_linears` swaps each ``nn.Linear`` for a
:class:`BF16Linear` that holds its weights in bf16 once and, on a CPU with oneDNN, prepacks them
into oneDNN's blocked layout (the ``mkldnn._reorder_linear_weight`` / ``_linear_pointwise`` kernels
inductor uses for CPU bf16 inference) with the following exact GELU fused into the matmul. On
other devices, or a torch without those kernels, it is a plain bf16 ``F.linear``.

Everything else (patch embedding, LayerNorms, the residual stream, CLS and position tokens) stays
fp32, so the output error is that of bf16 matmuls alone (within 1e-2 of fp32, tested), as under
autocast. Used by :class:`encoders.base.Encoder` for frozen ``precision="bf16"`` encoders in the
``linear`` (timm ViTs, no autocast) and ``autocast`` (ResNets: around the convolutions) modes.
"""

from __future__ import annotations

import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

ACTS = ("none", "gelu")


@functools.lru_cache(maxsize=None)
def onednn_linear_available() -> bool:
    """True when this torch can run a prepacked bf16 oneDNN linear on CPU (checked once, by running one)."""
    ops = getattr(torch.ops, "mkldnn", None)
    if not torch.backends.mkldnn.is_available() or ops is None:
        return False
    try:
        w = torch.randn(8, 16).to(torch.bfloat16)
        x = torch.randn(3, 16).to(torch.bfloat16)
        y = ops._linear_pointwise(x, ops._reorder_linear_weight(w, 3), None, "none", [], "")
        return bool(torch.allclose(y.float(), F.linear(x, w).float(), rtol=2e-2, atol=2e-2))
    except (RuntimeError, AttributeError, NotImplementedError):
        return False


class BF16Linear(nn.Module):
    """A frozen ``nn.Linear`` (optionally followed by exact GELU) computed in bf16: any float input,
    bf16 output ``[..., out_features]``.

    ``weight`` / ``bias`` keep ``nn.Linear``'s names and shapes (so state dicts stay compatible) in
    bf16. The oneDNN-packed copy is made on the first CPU call and remade whenever the weight
    changes (``load_state_dict``) or moves.

    Example:
        >>> lin = nn.Linear(16, 8)
        >>> BF16Linear(lin)(torch.randn(2, 5, 16)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(self, linear: nn.Linear, act: str = "none"):
        super().__init__()
        if act not in ACTS:
            raise ValueError(f"act={act!r}, expected one of {ACTS}")
        self.in_features, self.out_features, self.act = linear.in_features, linear.out_features, act
        self.weight = nn.Parameter(linear.weight.detach().to(torch.bfloat16).contiguous(), requires_grad=False)
        self.bias = (None if linear.bias is None else
                     nn.Parameter(linear.bias.detach().to(torch.bfloat16), requires_grad=False))
        self._packed: tuple[tuple, torch.Tensor] | None = None

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, act={self.act}"

    def _packed_weight(self, rows: int) -> torch.Tensor:
        w = self.weight
        key = (w.data_ptr(), w._version)  # the bias is passed as is, never packed
        if self._packed is None or self._packed[0] != key:
            self._packed = (key, torch.ops.mkldnn._reorder_linear_weight(w.detach(), rows))
        return self._packed[1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.bfloat16)
        if x.device.type == "cpu" and not torch.is_grad_enabled() and onednn_linear_available():
            flat = x.reshape(-1, self.in_features)
            y = torch.ops.mkldnn._linear_pointwise(flat, self._packed_weight(flat.shape[0]), self.bias, self.act, [],
                                                   "none" if self.act == "gelu" else "")
            return y.reshape(*x.shape[:-1], self.out_features)
        y = F.linear(x, self.weight, self.bias)
        return F.gelu(y) if self.act == "gelu" else y


def _fusable_mlp(m: nn.Module) -> bool:
    """A timm ``Mlp`` whose forward is ``fc1 -> exact GELU -> ...`` (GluMlp & co. apply act elsewhere)."""
    from timm.layers import Mlp

    return type(m) is Mlp and type(m.fc1) is nn.Linear and isinstance(m.act, nn.GELU) and m.act.approximate == "none"


def convert_linears(module: nn.Module) -> int:
    """Replace, in place, every ``nn.Linear`` under ``module`` by a :class:`BF16Linear`; returns how many.

    A timm ``Mlp`` (``fc1 -> act -> ... -> fc2``) with exact GELU gets it fused into ``fc1``
    (``act`` becomes ``Identity``). Only exact ``nn.Linear`` children are replaced, so
    ``nn.MultiheadAttention``'s ``out_proj`` (a subclass whose weight it reads directly) stays.
    """
    n = 0
    for parent in list(module.modules()):
        fuse = _fusable_mlp(parent)
        for name, child in list(parent.named_children()):
            if type(child) is nn.Linear:
                act = "gelu" if fuse and name == "fc1" else "none"
                setattr(parent, name, BF16Linear(child, act))
                n += 1
        if fuse:
            parent.act = nn.Identity()
    return n
