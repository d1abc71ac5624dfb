"""The model artifact format as data: file names, format tag, the ``meta.json`` keys, and the
layer structure of the paper's correction net and of the closed-form models' arrays.

Both the torch net (:mod:`.models`) and the numpy forward pass (:mod:`.infer`) are built from
:data:`NET`, and the loader (:mod:`.artifact`) checks saved tensors against the same shapes, so
the three cannot drift apart. numpy only; nothing here reads or writes files.

The correction net g_θ (section 3.2.3, widths fixed by Table 1's parameter counts)::

    h0 = tanh(W_in x)                       d_in -> 128
    h1 = h0 + tanh(W12 tanh(W11 h0))        residual block, two 128x128 layers
    h2 = h1 + tanh(W22 tanh(W21 h1))        residual block, two 128x128 layers
    h3 = tanh(W3 h2)                        128 -> 64 (widths differ: no skip)
    g  = W_out h3                           64 -> 1
"""

from __future__ import annotations

from dataclasses import dataclass

FORMAT = "tecctl-surrogate/1"  # unchanged since the first release: old model dirs still load
WEIGHTS = "model.safetensors"
META = "meta.json"

# keys every meta.json carries, whatever the model kind (load_artifact refuses a file without)
META_IDENTITY = ("format", "tecctl_version", "created")
META_COMMON = ("module", "variant", "features", "lags", "lag_s", "decimate", "u_mode", "t_amb",
               "physics", "physics_only", "architecture", "training", "budget", "data",
               "metrics", "weights", "weights_sha256", "greybox")
META_PAPER = ("normalisation",)  # pinn / physfeat / nn
META_EFFICIENT = ("target_stencil", "base", "kernel")  # arxk / arx / ridge


@dataclass(frozen=True)
class Dense:
    """One affine layer ``name`` of ``width`` outputs, then ``activation`` (None: linear)."""

    name: str
    width: int
    activation: str | None = "tanh"


@dataclass(frozen=True)
class Residual:
    """``h + act(W_b act(W_a h))``: two square layers of the running width, with a skip."""

    names: tuple[str, str]
    activation: str = "tanh"


@dataclass(frozen=True)
class NetSchema:
    """The correction net's stages in forward order; weights are ``<layer>.weight`` of shape
    (out, in) (torch's layout) and ``<layer>.bias`` of shape (out,)."""

    stages: tuple[Dense | Residual, ...]

    @property
    def layers(self) -> tuple[str, ...]:
        """Layer names in forward order (also the torch modules' registration order)."""
        out: list[str] = []
        for s in self.stages:
            out.extend([s.name] if isinstance(s, Dense) else s.names)
        return tuple(out)

    @property
    def weight_keys(self) -> tuple[str, ...]:
        return tuple(f"{layer}.{kind}" for layer in self.layers for kind in ("weight", "bias"))

    @property
    def hidden(self) -> list[int]:
        """The width after each stage but the output one (``architecture.hidden``)."""
        widths: list[int] = []
        for s in self.stages[:-1]:
            widths.append(s.width if isinstance(s, Dense) else widths[-1])
        return widths

    def layer_dims(self, d_in: int) -> dict[str, tuple[int, int]]:
        """``{layer: (d_out, d_in)}`` for a net taking ``d_in`` features."""
        dims: dict[str, tuple[int, int]] = {}
        width = d_in
        for s in self.stages:
            if isinstance(s, Dense):
                dims[s.name] = (s.width, width)
                width = s.width
            else:
                for name in s.names:
                    dims[name] = (width, width)
        return dims

    def shapes(self, d_in: int) -> dict[str, tuple[int, ...]]:
        """The expected tensor shapes, ``{"<layer>.weight": (out, in), "<layer>.bias": (out,)}``."""
        out: dict[str, tuple[int, ...]] = {}
        for layer, (d_out, d_prev) in self.layer_dims(d_in).items():
            out[f"{layer}.weight"] = (d_out, d_prev)
            out[f"{layer}.bias"] = (d_out,)
        return out

    def parameters(self, d_in: int) -> int:
        total = 0
        for shape in self.shapes(d_in).values():
            n = 1
            for d in shape:
                n *= d
            total += n
        return total


NET = NetSchema(stages=(
    Dense("inp", 128),
    Residual(("b1a", "b1b")),
    Residual(("b2a", "b2b")),
    Dense("mid", 64),
    Dense("out", 1, activation=None),
))
LAYERS = NET.layers
WEIGHT_KEYS = NET.weight_keys
ACTIVATION = "tanh"  # the only activation the net uses (architecture.activation)
RESIDUAL_NOTE = "two blocks of two 128x128 layers"  # architecture.residual, as written since v1

# ---- the closed-form models (tecctl.surrogate.efficient) ----------------------------------------

EFFICIENT_VARIANTS = ("arxk", "arx", "ridge")
BASE_FEATURES = {
    "arx": ["1", "dT", "dT_lag1", "dT_lag2", "u", "u_lag1", "u_lag2", "u2"],
    "ridge": ["1", "dT", "dT_lag1", "dT_lag2", "u", "u_lag1", "u_lag2", "u2", "u2_lag1",
              "u2_lag2", "u_dT", "u_dT_lag1", "u_dT_lag2", "dT_sq"],
}
BASE_FEATURES["arxk"] = BASE_FEATURES["arx"]
KERNEL_INPUTS = ["T", "T_lag1", "T_lag2", "u", "u_lag1", "u_lag2"]


def efficient_shapes(variant: str, n_centers: int) -> dict[str, tuple[int, ...]]:
    """The tensors of a closed-form model: ``base.coef`` (n_regressors,), and for ``arxk``
    ``kernel.centers`` (n_centers, len(KERNEL_INPUTS)) and ``kernel.alpha`` (n_centers,)."""
    out: dict[str, tuple[int, ...]] = {"base.coef": (len(BASE_FEATURES[variant]),)}
    if variant == "arxk":
        out["kernel.centers"] = (n_centers, len(KERNEL_INPUTS))
        out["kernel.alpha"] = (n_centers,)
    return out
