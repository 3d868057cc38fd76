"""The DDQN update as one hand-fused kernel: :meth:`~schedcp_cli.rl.ddqn.DDQNAgent.update`'s step, faster.

The same arithmetic as the autograd step (the tests compare them step by step, to float rounding): one online pass
over [s; s'] of which only the s half is differentiated (autograd would differentiate all 2B rows), the target pass
over s', the Huber / MSE gradient written straight into the agent's flat gradient buffer, the norm clip as one
reduction, and one fused Adam step over the flat parameter tensor. Opt-in (``[ddqn] fused = true``,
``DDQNConfig.fused``): the autograd step is the one a reader meets first and the default; this kernel pays at the
paper's 500 / 250 / 125 network and batch 64 (``schedcp bench train --update fused,autograd`` measures both side by
side; docs/training.md has the figures).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

# What this kernel is handed, by duck type (rl/ddqn.py imports this module, so it names neither class): a QNetwork
# (``.net``, a Sequential; ``.dueling``; with dueling, the ``.value`` and ``.advantage`` heads) and a DDQNAgent
# (``.online``, ``.target``, ``.cfg``, ``.grad_views`` and the flat parameter tensor its optimiser steps).
QNetwork = Any
DDQNAgent = Any


def linear_layers(net: QNetwork) -> list[nn.Linear]:
    """The Linear layers of a ``Linear (ReLU Linear)*`` network, in order, or of a dueling network's body
    ``(Linear ReLU)*`` (any other shape is refused)."""
    layers = [m for m in net.net if isinstance(m, nn.Linear)]
    acts = [m for m in net.net if not isinstance(m, nn.Linear)]
    relus = len(layers) if net.dueling else len(layers) - 1
    if len(acts) != relus or not all(isinstance(m, nn.ReLU) for m in acts):  # pragma: no cover
        raise TypeError("the fused update expects Linear (ReLU Linear)* networks, or (Linear ReLU)* and two heads")
    return layers


def _forward(layers: list[nn.Linear], heads: tuple[nn.Linear, nn.Linear] | None, x: torch.Tensor,
             keep: int = 0) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Q(x, .) through ``layers`` (a ReLU after each but the last; after every one with dueling ``heads`` (value,
    advantage): Q = V + A - mean A, as QNetwork.forward). Returns Q and each layer's input (and, with heads, their
    input last) over the first ``keep`` rows."""
    inputs = []
    h = x
    last = len(layers) - (0 if heads else 1)
    for i, layer in enumerate(layers):
        inputs.append(h[:keep])
        h = torch.addmm(layer.bias, h, layer.weight.t())
        if i < last:
            h.clamp_min_(0.0)
    if heads is None:
        return h, inputs
    inputs.append(h[:keep])
    value, advantage = heads
    adv = torch.addmm(advantage.bias, h, advantage.weight.t())
    return torch.addmm(value.bias, h, value.weight.t()) + adv - adv.mean(dim=1, keepdim=True), inputs


class FusedUpdate:
    """``FusedUpdate(agent)(batch)``: one step of eq. (update) on ``agent``, as :meth:`DDQNAgent.update` takes it;
    returns the TD loss before the step. A dueling head (V + A - mean A) is differentiated by hand too."""

    def __init__(self, agent: DDQNAgent):
        self.agent = agent
        self.layers = linear_layers(agent.online)
        self.target_layers = linear_layers(agent.target)
        self.dueling = bool(agent.online.dueling)
        self.heads = (agent.online.value, agent.online.advantage) if self.dueling else None
        self.target_heads = (agent.target.value, agent.target.advantage) if self.dueling else None
        views = agent.grad_views  # flat.grad shaped as each parameter: (weight, bias) per Linear layer, heads last
        self.views = list(views)
        self.grads = list(zip(views[0::2], views[1::2], strict=True))

    @torch.no_grad()
    def __call__(self, batch: tuple[np.ndarray, ...]) -> float:
        agent, cfg = self.agent, self.agent.cfg
        s, a, r, s2, d = (torch.from_numpy(x) for x in batch)
        b = s.shape[0]
        rows = torch.arange(b)
        # online forward over [s; s'], keeping each layer's input over the s half for the backward pass
        h, inputs = _forward(self.layers, self.heads, torch.cat([s, s2]), keep=b)
        q = h[:b][rows, a]
        a2 = h[b:].argmax(dim=1)
        g, _ = _forward(self.target_layers, self.target_heads, s2)
        y = r + cfg.bootstrap_discount * (1.0 - d) * g[rows, a2]  # the double-Q target of eq. (update)
        diff = q - y
        if cfg.loss == "huber":
            ad = diff.abs()
            loss = torch.where(ad < 1.0, 0.5 * diff * diff, ad - 0.5).mean()
            dq = diff.clamp(-1.0, 1.0) / b
        else:
            loss = (diff * diff).mean()
            dq = diff * (2.0 / b)
        # backward over the s half only: dL/dQ is non-zero at the taken action
        dz = torch.zeros(b, agent.num_actions)
        dz[rows, a] = dq
        last = len(self.layers) - 1
        if self.heads is not None:  # Q = V + A - mean A: dV = sum_a dQ, dA = dQ - mean_a dQ
            z = inputs[-1]
            dv = dz.sum(1, keepdim=True)
            da = dz - dz.mean(1, keepdim=True)
            for (gw, gb), grad in zip(self.grads[-2:], (dv, da), strict=True):
                gw.copy_(torch.mm(grad.t(), z))
                torch.sum(grad, 0, out=gb)
            dz = torch.mm(dv, self.heads[0].weight) + torch.mm(da, self.heads[1].weight)
            dz = torch.ops.aten.threshold_backward(dz, z, 0.0)
        for i in range(last, -1, -1):
            gw, gb = self.grads[i]
            torch.mm(dz.t(), inputs[i], out=gw)
            torch.sum(dz, 0, out=gb)
            if i > 0:
                dz = torch.mm(dz, self.layers[i].weight)
                dz = torch.ops.aten.threshold_backward(dz, inputs[i], 0.0)
        # clip_grad_norm_: scale by min(1, max_norm / (norm + 1e-6)), the norm taken as torch takes it (the norm of
        # the per-parameter norms), so that a clipped step rounds as the autograd step's does
        flat_grad = agent.flat.grad
        assert flat_grad is not None  # allocated by flatten_parameters, never unset
        norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(self.views)))
        flat_grad.mul_(torch.clamp(cfg.grad_clip / (norm + 1e-6), max=1.0))
        with torch.enable_grad():
            agent.opt.step()
        agent.updates += 1
        return float(loss)
