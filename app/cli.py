"""The app's sub-commands of `diffphy`: `diffphy studio` (the same as `diffphy-studio`). The core's
CLI finds `register` through the `diffphy.commands` entry point (pyproject.toml), so the core never
imports the app; this module imports no viser, so `diffphy --help` stays light."""
from __future__ import annotations

from .cli_args import add_arguments


def register(sub) -> None:
    p = sub.add_parser("studio", help="open the studio web app (Viser) on a clip or a project")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .main import run as run_app

    return run_app(args)
