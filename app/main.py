"""`diffphy-studio`: start the studio web app.

    diffphy-studio                                   # the built-in demo clip
    diffphy-studio --video V.mp4 --estimates E.npz   # a new project (default folder: runs/studio/<name>)
    diffphy-studio --project DIR                     # reopen a project

Binds 127.0.0.1 by default; pass --host 0.0.0.0 (with --token) to serve a network.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from app.cli_args import add_arguments
from diffphy_core.errors import DiffPhyError, InputError
from diffphy_core.session import SESSION_FILE, Session

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
__all__ = ["add_arguments", "open_session", "start", "loop", "run", "main"]


def open_session(args) -> Session:
    """The project the arguments name; the built-in demo when they name none."""
    s = _open_session(args)
    ref = getattr(args, "reference", None)
    if ref is not None:
        attach_reference(s, ref)
    return s


def attach_reference(s: Session, path: Path) -> None:
    """Give the project the clip's ground truth, refused unless it covers the clip's frames."""
    from diffphy_core import estimates

    ref, est = estimates.load(path), estimates.load(s.estimates_path)
    if ref.n_frames != est.n_frames:
        raise InputError(path, f"has {ref.n_frames} frames but the clip's estimates have {est.n_frames}.",
                         "pass the ground truth of this clip (same start and length).", "keypoints_2d")
    s.set_reference(path)


def _open_session(args) -> Session:
    if args.estimates is not None:
        folder = args.project or Path("runs") / "studio" / args.estimates.stem
        if (folder / SESSION_FILE).exists():
            import filecmp

            s = Session.open(folder)
            if s.estimates_path is not None and s.estimates_path.exists() and args.estimates.exists() \
                    and filecmp.cmp(s.estimates_path, args.estimates, shallow=False):
                return s  # the same clip again: carry on with its edits
            raise InputError(folder, "already holds a project made from other estimates.",
                             "reopen it with --project alone, or pass another --project folder.")
        from diffphy_core import estimates, video

        n = video.probe(args.video).n_frames if args.video is not None else None
        estimates.load(args.estimates, n_video_frames=n)  # refuse bad inputs before creating anything
        return Session.create(folder, estimates_path=args.estimates, video_path=args.video)
    if args.video is not None:
        raise InputError(args.video, "a video needs its kinematic estimates.",
                         "pass --estimates E.npz too (make them with `diffphy estimate V.mp4 --out E.npz`).")
    if args.project is not None:
        return Session.open(args.project)
    return demo_session()


def demo_session() -> Session:
    """The built-in demo clip's project, beside the demo (not inside it: the demo folder is
    replaced whole when the generator changes). A project made from an older demo starts over."""
    import filecmp
    import shutil

    from diffphy_core import synth

    demo = Path(synth.demo.ensure_builtin_demo())
    folder = demo.parent / "studio-demo"
    if (folder / SESSION_FILE).exists():
        s = Session.open(folder)
        if s.estimates_path is not None and s.estimates_path.exists() and \
                filecmp.cmp(s.estimates_path, demo / "estimates.npz", shallow=False):
            if s.reference_name is None and (demo / "ground_truth.npz").exists():
                s.set_reference(demo / "ground_truth.npz")  # a project made before the studio showed ground truth
            return s
        shutil.rmtree(folder)
    video_path, gt = demo / "video.mp4", demo / "ground_truth.npz"
    return Session.create(folder, estimates_path=demo / "estimates.npz",
                          video_path=video_path if video_path.exists() else None,
                          reference_path=gt if gt.exists() else None)


def start(args, verbose: bool = True):
    """Start the server and the studio; returns (server, studio, url). The caller runs the loop."""
    import viser

    from diffphy_core.jax_setup import configure

    from . import auth, core
    from .studio import Studio

    configure()  # float64 and the on-disk compile cache: the second start skips most compiling
    session = open_session(args)
    if verbose:
        print(f"diffphy-studio: preparing {session.folder} (body, ground, kinematic track; the first run "
              "compiles for a minute or two)…", flush=True)
    tracks = core.build_tracks(session)  # before the server, so bad inputs leave nothing running
    if args.token:
        auth.require_token(args.token)
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    server.gui.configure_theme(show_share_button=False, control_width="large", dark_mode=False)
    studio = Studio(server, session, max_upload_bytes=int(args.max_upload_mb * 1e6), tracks=tracks)
    host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    url = f"http://{host}:{server.get_port()}/" + (f"?token={args.token}" if args.token else "")
    if verbose:
        if args.host not in LOCAL_HOSTS:
            print(f"diffphy-studio: warning: serving on {args.host}, reachable from other machines"
                  + ("" if args.token else " without a token: pass --token"), file=sys.stderr)
        print(f"diffphy-studio: open {url}  (project {session.folder})", flush=True)
    return server, studio, url


def loop(studio, stop: threading.Event | None = None, period_s: float = 1.0 / 60.0) -> None:
    """The one loop that updates the scene (callbacks only set flags)."""
    while stop is None or not stop.is_set():
        t0 = time.time()
        try:
            studio.tick()
        except DiffPhyError as e:
            studio.notify(None, "Error", str(e), "red")
        time.sleep(max(0.0, period_s - (time.time() - t0)))


def run(args) -> int:
    server, studio, _ = start(args)
    try:
        loop(studio)
    finally:
        server.stop()
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="diffphy-studio", description="DiffPhy Studio web app (Viser).")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except DiffPhyError as e:
        print(f"diffphy-studio: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
