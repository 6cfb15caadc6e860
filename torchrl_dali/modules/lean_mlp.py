"""A lean evaluation of TorchRL's DreamerV3 MLPs: same parameters, same function, a hand-written backward.

A :class:`~torchrl.modules.DreamerV3MLP` is a stack of ``Linear -> RMSNorm ->
SiLU`` layers (then a plain ``Linear`` when it has an output size). Run through
autograd, every RMSNorm is six small operators forward and a dozen backward; at
the tiny preset (widths 64) they cost about as much as the matmuls. :class:`MLPHeads`
evaluates several such MLPs that read **the same input** (the world model's
decoder, reward and continue heads all read ``[z, h(, c)]``) as one autograd
node, RMSNorm and SiLU with their analytic backward (``r (g - n mean(g n))``
for RMSNorm's input, ``n = a r`` the normalised pre-activation) and the shared
input's gradient accumulated over the heads in place (``addmm_``).

Values equal the modules' own evaluation up to floating-point summation order
(the RMSNorm forward is the same formula as :func:`torch.nn.functional.rms_norm`).
TorchRL's RMSNorm computes in float32 whatever the module's dtype; this one
computes in the input's dtype.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules.models.model_based import _DreamerV3RMSNorm

__all__ = ["MLPHeads", "mlp_layers"]


def mlp_layers(module: nn.Module) -> list[tuple[nn.Linear, _DreamerV3RMSNorm | None, bool]] | None:
    """``[(linear, rms_norm or None, silu)]`` of a DreamerV3 MLP (or its ``Sequential``); None for anything else."""
    sequential = getattr(module, "model", module)
    if not isinstance(sequential, nn.Sequential) or not len(sequential):
        return None
    layers = []
    for child in sequential:
        if type(child) is nn.Linear and child.bias is not None:
            layers.append([child, None, False])
        elif type(child) is _DreamerV3RMSNorm and layers and layers[-1][1] is None and not layers[-1][2]:
            layers[-1][1] = child
        elif type(child) is nn.SiLU and layers and not layers[-1][2]:
            layers[-1][2] = True
        else:
            return None
    return [tuple(layer) for layer in layers]


def _layout_and_weights(heads: list[list]) -> tuple[tuple, list[torch.Tensor]]:
    layout, weights = [], []
    for layers in heads:
        head = []
        for linear, norm, act in layers:
            head.append((norm is not None, norm.eps if norm is not None else 0.0, act))
            weights += [linear.weight, linear.bias] + ([norm.weight] if norm is not None else [])
        layout.append(tuple(head))
    return tuple(layout), weights


def _unpack(layout: tuple, weights: tuple) -> list[list[tuple]]:
    """Per head, per layer: ``(weight, bias, norm_weight or None, eps, act)``."""
    heads, index = [], 0
    for head in layout:
        layers = []
        for has_norm, eps, act in head:
            weight, bias = weights[index], weights[index + 1]
            norm = weights[index + 2] if has_norm else None
            index += 3 if has_norm else 2
            layers.append((weight, bias, norm, eps, act))
        heads.append(layers)
    return heads


class MLPHeads(torch.autograd.Function):
    """Several DreamerV3 MLPs on one shared input, as one autograd node (see the module docstring).

    Call :meth:`run`; ``apply(layout, x, *weights)`` is the raw form.

    Examples:
        >>> import torch
        >>> from torchrl.modules import DreamerV3MLP
        >>> heads = [DreamerV3MLP(6, 3, depth=2, num_cells=8), DreamerV3MLP(6, 1, depth=2, num_cells=8)]
        >>> x = torch.randn(4, 6)
        >>> outputs = MLPHeads.run(heads, x)
        >>> [torch.allclose(out, head(x), atol=1e-6) for out, head in zip(outputs, heads)]
        [True, True]
    """

    @staticmethod
    def supports(*modules: nn.Module) -> bool:
        """Whether every module is a ``Linear [-> RMSNorm] [-> SiLU]`` stack with biases, float32 or float64."""
        for module in modules:
            layers = mlp_layers(module)
            if layers is None:
                return False
            if any(p.dtype not in (torch.float32, torch.float64) for p in module.parameters()):
                return False
        return True

    @staticmethod
    def run(modules: list[nn.Module], x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The outputs of ``modules`` (each must pass :meth:`supports`) on the shared input ``x`` ``[*B, in]``."""
        layout, weights = _layout_and_weights([mlp_layers(module) for module in modules])
        return MLPHeads.apply(layout, x, *weights)

    @staticmethod
    def forward(ctx, layout, x, *weights):
        heads = _unpack(layout, weights)
        batch = x.shape[:-1]
        flat = x.reshape(-1, x.shape[-1])
        saved, outputs = [], []  # per layer: (input, normalised pre-activation, rsqrt, SiLU input), None if absent
        for layers in heads:
            current = flat
            for index, (weight, bias, norm, eps, act) in enumerate(layers):
                value = torch.addmm(bias, current, weight.t())
                normed = rstd = None
                if norm is not None:
                    rstd = (value.pow(2).mean(-1, keepdim=True) + eps).rsqrt()
                    normed = value * rstd
                    value = normed * norm
                saved += [current if index else None, normed, rstd, value if act else None]
                current = torch.nn.functional.silu(value) if act else value
            outputs.append(current.reshape(*batch, current.shape[-1]))
        ctx.layout, ctx.batch, ctx.count = layout, batch, len(weights)
        ctx.save_for_backward(flat, *weights, *saved)
        return tuple(outputs)

    @staticmethod
    def backward(ctx, *grads):
        tensors = ctx.saved_tensors
        flat, weights, saved = tensors[0], tensors[1 : 1 + ctx.count], tensors[1 + ctx.count :]
        heads = _unpack(ctx.layout, weights)
        out, x_grad, offset = [], None, 0
        for layers, grad in zip(heads, grads, strict=True):
            records = [saved[offset + 4 * i : offset + 4 * i + 4] for i in range(len(layers))]
            offset += 4 * len(layers)
            head_grads = []
            g = grad.reshape(-1, grad.shape[-1])
            for index in range(len(layers) - 1, -1, -1):
                weight, _, norm, _, act = layers[index]
                current, normed, rstd, act_input = records[index]
                if act:
                    g = torch.ops.aten.silu_backward(g, act_input)
                norm_grad = None
                if norm is not None:
                    norm_grad = (g * normed).sum(0)
                    g = g * norm
                    g = rstd * (g - normed * (g * normed).mean(-1, keepdim=True))
                head_grads[:0] = [g.t().mm(flat if index == 0 else current), g.sum(0)]
                head_grads[2:2] = [norm_grad] if norm is not None else []
                if index:
                    g = g.mm(weight)
                elif ctx.needs_input_grad[1]:
                    # The shared input's gradient: the sum over the heads.
                    x_grad = g.mm(weight) if x_grad is None else x_grad.addmm_(g, weight)
            out += head_grads
        if x_grad is not None:
            x_grad = x_grad.reshape(*ctx.batch, flat.shape[-1])
        return (None, x_grad, *out)
