"""The paper's three surrogate variants (Table 1) in torch.

The correction network g_θ (section 3.2.3, layout fixed by Table 1's parameter counts)::

    h0 = tanh(W_in x)                       d_in -> 128
    h1 = h0 + tanh(W12 tanh(W11 h0))        residual block, two 128x128 layers
    h2 = h1 + tanh(W22 tanh(W21 h1))        residual block, two 128x128 layers
    h3 = tanh(W3 h2)                        128 -> 64 (widths differ: no skip)
    g  = W_out h3                           64 -> 1, weights ~ N(0, 0.01), bias 0

12 inputs: 76,033 parameters; 7 inputs: 75,393. Hidden weights are Xavier-uniform (tanh gain 1),
hidden biases zero. Variants: ``pinn`` = frozen one-node physics f(T, u) + g_θ(12 inputs);
``physfeat`` = g_θ(12 inputs); ``nn`` = g_θ(7 raw inputs).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tecctl.plant.onenode import OneNodeParams, torch_onenode
from tecctl.surrogate.artifact import LAYERS  # weight names in forward order (safetensors keys)

HIDDEN = (128, 128, 128, 64)
OUT_STD = 0.01



class CorrectionNet(nn.Module):
    def __init__(self, d_in: int, generator: torch.Generator | None = None) -> None:
        super().__init__()
        w = HIDDEN[0]
        self.inp = nn.Linear(d_in, w)
        self.b1a, self.b1b = nn.Linear(w, w), nn.Linear(w, w)
        self.b2a, self.b2b = nn.Linear(w, w), nn.Linear(w, w)
        self.mid = nn.Linear(w, HIDDEN[3])
        self.out = nn.Linear(HIDDEN[3], 1)
        with torch.no_grad():
            for name in LAYERS[:-1]:
                lin = getattr(self, name)
                nn.init.xavier_uniform_(lin.weight, generator=generator)
                nn.init.zeros_(lin.bias)
            nn.init.normal_(self.out.weight, 0.0, OUT_STD, generator=generator)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = torch.tanh(self.inp(x))
        h = h + torch.tanh(self.b1b(torch.tanh(self.b1a(h))))
        h = h + torch.tanh(self.b2b(torch.tanh(self.b2a(h))))
        h = torch.tanh(self.mid(h))
        return self.out(h).squeeze(-1)


class Surrogate(nn.Module):
    """dT/dt = base(T, u) + g_θ(x); base is the frozen one-node model (PINN) or zero."""

    def __init__(self, d_in: int, physics: OneNodeParams | None = None,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.net = CorrectionNet(d_in, generator)
        self.physics: Any = torch_onenode(physics) if physics is not None else None

    def base(self, t: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if self.physics is None:
            return torch.zeros_like(t)
        return self.physics(t, u)

    def forward(self, xz: torch.Tensor, t: torch.Tensor, u: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(prediction, correction) for z-scored inputs ``xz`` and raw T (°C), u (A)."""
        g = self.net(xz)
        return self.base(t, u) + g, g


def count_parameters(module: nn.Module) -> int:
    """Trainable parameters (the frozen physics registers buffers, not parameters)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def state_arrays(net: CorrectionNet) -> dict[str, Any]:
    """The weights as float32 numpy arrays keyed ``<layer>.weight`` / ``<layer>.bias``."""
    return {k: v.detach().cpu().numpy().astype("float32").copy()
            for k, v in net.state_dict().items()}


def load_state_arrays(net: CorrectionNet, arrays: dict[str, Any]) -> None:
    net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in arrays.items()})
