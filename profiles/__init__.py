"""Built-in excitation profiles and control scenarios (TOML data, installed with tecctl)."""
