"""CLI sub-commands (see diffphy_core/cli.py)."""
