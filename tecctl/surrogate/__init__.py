"""Per-module surrogates of the cold-side dynamics dT/dt (the seed paper's section 3.2).

* :mod:`.features` — sweep log → decimated, lagged rows, targets, splits, budgets (numpy)
* :mod:`.models` — the PINN / PhysFeat / NN variants of Table 1 (torch)
* :mod:`.train` — one fit on one budget, leak-free (torch)
* :mod:`.metrics` — Table 2's columns
* :mod:`.schema` — the artifact format as data (files, meta keys, the net's layers, array shapes)
* :mod:`.artifact` — the one save / load of every model kind (safetensors + JSON, no pickle);
  :mod:`.validate` — its checks against the schema
* :mod:`.predictor` — the numpy :class:`~tecctl.surrogate.predictor.Predictor` interface
* :mod:`.infer` — numpy-only forward pass for the control loop; :func:`.infer.load_predictor`
* :mod:`.efficient` — the closed-form arxk / arx / ridge models (:mod:`.efficient_model` math,
  :mod:`.efficient_fit` fitting)
* :mod:`.plots` — Figures 2, 3, 4 (matplotlib, lazily)

Dependencies point one way: torch only in models / train (fitting); artifact, infer and the
loader import neither torch nor matplotlib, nor does importing this package.
"""

from tecctl.surrogate.artifact import FORMAT, find_models, load_model
from tecctl.surrogate.features import VARIANTS, build_dataset, feature_names, parse_budget

__all__ = ["FORMAT", "VARIANTS", "build_dataset", "feature_names", "find_models", "load_model",
           "parse_budget"]
