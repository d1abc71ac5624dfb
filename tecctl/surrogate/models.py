"""The paper's three surrogate variants (Table 1) in torch.

The correction network g_θ is built from :data:`tecctl.surrogate.schema.NET` (its docstring
draws the layers); the output layer's weights are ~ N(0, 0.01), its bias 0.

12 inputs: 76,033 parameters; 7 inputs: 75,393. Hidden weights are Xavier-uniform (tanh gain 1),
hidden biases zero. Variants: ``pinn`` = frozen one-node physics f(T, u) + g_θ(12 inputs);
``physfeat`` = g_θ(12 inputs); ``nn`` = g_θ(7 raw inputs).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tecctl.plant.onenode import OneNodeParams, torch_onenode
from tecctl.surrogate.schema import NET, Dense

OUT_STD = 0.01
HIDDEN = tuple(NET.hidden)


def _act(name: str | None) -> Any:
    if name is None:
        return lambda h: h
    if name == "tanh":
        return torch.tanh
    raise ValueError(f"unknown activation {name!r}")


class CorrectionNet(nn.Module):
    """g_θ built from :data:`tecctl.surrogate.schema.NET`: one ``nn.Linear`` attribute per layer
    (so the state dict keys are the artifact's tensor names), applied stage by stage."""

    def __init__(self, d_in: int, generator: torch.Generator | None = None) -> None:
        super().__init__()
        for layer, (d_out, d_prev) in NET.layer_dims(d_in).items():
            setattr(self, layer, nn.Linear(d_prev, d_out))
        last = NET.layers[-1]
        with torch.no_grad():
            for name in NET.layers[:-1]:
                lin = getattr(self, name)
                nn.init.xavier_uniform_(lin.weight, generator=generator)
                nn.init.zeros_(lin.bias)
            nn.init.normal_(getattr(self, last).weight, 0.0, OUT_STD, generator=generator)
            nn.init.zeros_(getattr(self, last).bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(n, d_in) z-scored rows -> (n,) corrections."""
        h = x
        for stage in NET.stages:
            if isinstance(stage, Dense):
                h = _act(stage.activation)(getattr(self, stage.name)(h))
            else:
                act = _act(stage.activation)
                a, b = (getattr(self, n) for n in stage.names)
                h = h + act(b(act(a(h))))
        return h.squeeze(-1)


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
