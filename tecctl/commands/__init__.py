"""The CLI's commands, one module each; :mod:`tecctl.cli` assembles them."""
