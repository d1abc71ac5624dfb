"""Per-module surrogates of the cold-side dynamics dT/dt (the seed paper's section 3.2).

* :mod:`.features` — sweep log → decimated, lagged rows, targets, splits, budgets (numpy)
* :mod:`.models` — the PINN / PhysFeat / NN variants of Table 1 (torch)
* :mod:`.train` — one fit on one budget, leak-free (torch)
* :mod:`.metrics` — Table 2's columns
* :mod:`.artifact` — safetensors + JSON model directories (no pickle)
* :mod:`.infer` — numpy-only forward pass for the control loop
* :mod:`.plots` — Figures 2, 3, 4 (matplotlib, lazily)

Importing this package imports neither torch nor matplotlib.
"""

from tecctl.surrogate.artifact import FORMAT, find_models, load_model
from tecctl.surrogate.features import VARIANTS, build_dataset, feature_names, parse_budget

__all__ = ["FORMAT", "VARIANTS", "build_dataset", "feature_names", "find_models", "load_model",
           "parse_budget"]
