"""`diffphy studio`: the same as `diffphy-studio` (the web app lives in the `app` package)."""
from __future__ import annotations


def register(sub) -> None:
    from app.main import add_arguments

    p = sub.add_parser("studio", help="open the studio web app (Viser) on a clip or a project")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from app.main import run as run_app

    return run_app(args)
