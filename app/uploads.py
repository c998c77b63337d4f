"""Uploaded inputs: a video or estimates file is stored in the project and read on its own
(`read_upload`), then loaded with the partner it fits, the other upload waiting else the loaded
clip's (`pair`); one that fits neither waits, and `mismatch_message` says why and what to do.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from diffphy_core import estimates as estimates_mod
from diffphy_core.errors import InputError
from diffphy_core.session import Session

from .state import Tracks

#: the partner each kind of input waits for
PARTNER = {"video": "estimates", "estimates": "video"}


@dataclasses.dataclass
class PendingInput:
    """A video or estimates file (uploaded, or the clip's own when loaded=True), with what pairing needs."""
    kind: str  # "video" | "estimates"
    path: Path
    name: str
    n_frames: int
    fps: float
    loaded: bool = False

    def fits(self, other: "PendingInput") -> bool:
        # the tolerance of estimates.validate(n_video_frames=...): decoders disagree on a last frame
        return abs(self.n_frames - other.n_frames) <= 1

@dataclasses.dataclass(frozen=True)
class Pairing:
    """What an upload leads to: the inputs to load (`paths`, Session.set_inputs keywords) and the
    waiting kinds that settles, or, with paths None, a wait: the notification's title and text."""
    paths: dict[str, Path] | None
    settled: tuple[str, ...] = ()
    title: str = ""
    message: str = ""


def read_upload(session: Session, upload, kind: str, max_upload_bytes: int) -> PendingInput:
    """Store an upload (viser's UploadedFile) in the project and read it: a video is probed,
    estimates in any importer's format are loaded (and saved as .npz beside a non-npz original)."""
    path = session.store_upload(upload.name, upload.content, max_upload_bytes)
    from diffphy_core import video

    if kind == "video":
        info = video.probe(path)
        return PendingInput("video", path, path.name, info.n_frames, info.fps)
    est = load_any_estimates(path)
    npz = path.with_suffix(".npz") if path.suffix != ".npz" else path
    if npz != path:
        estimates_mod.save(est, npz)
    return PendingInput("estimates", npz, path.name, est.n_frames, est.fps)


def loaded_input(session: Session, tracks: Tracks, kind: str) -> PendingInput | None:
    """The clip's current video or estimates, described like an upload (None: no video)."""
    if kind == "estimates":
        return PendingInput("estimates", session.estimates_path, Path(session.estimates_name).name,
                            tracks.n_frames, float(tracks.est.fps), loaded=True)
    if session.video_path is None:
        return None
    from diffphy_core import video

    info = video.probe(session.video_path)
    return PendingInput("video", session.video_path, Path(session.video_name).name, info.n_frames,
                        info.fps, loaded=True)


def pair(item: PendingInput, waiting: PendingInput | None, loaded: PendingInput | None, n_loaded: int) -> Pairing:
    """Pair a read upload with the other kind's waiting upload, else with the loaded clip's
    (`loaded`; None: the project has no video, and estimates alone make a clip), else wait."""
    kind, other = item.kind, PARTNER[item.kind]
    for partner in (waiting, loaded):
        if partner is None or not item.fits(partner):
            continue
        paths = {f"{kind}_path": item.path}
        if partner is waiting:
            paths[f"{other}_path"] = waiting.path
        return Pairing(paths, (kind, other) if partner is waiting else (kind,))
    if loaded is None and other == "video":  # a project without video: estimates alone make a clip
        return Pairing({"estimates_path": item.path}, (kind,))
    vid, est = (item, waiting or loaded) if kind == "video" else (waiting or loaded, item)
    return Pairing(None, title=f"{item.name}: waiting for its {other}",
                   message=mismatch_message(vid, est, item, n_loaded))


def mismatch_message(vid: PendingInput, est: PendingInput, new: PendingInput, n_loaded: int) -> str:
    """Why a video and estimates do not make a clip, and what to do, for a user who uploaded `new`."""
    nv, fv, ne, fe = vid.n_frames, vid.fps, est.n_frames, est.fps
    dv, de = nv / fv, ne / fe

    def desc(x):
        whose = "the loaded clip's " if x.loaded else ""
        verb = "has" if x.kind == "video" else "have"
        return f"{whose}{x.kind} `{x.name}` {verb} {x.n_frames} frames ({x.n_frames / x.fps:.2f} s at {x.fps:g} fps)"

    first = desc(vid)
    text = (f"{first[:1].upper()}{first[1:]} but {desc(est)}, so they are not loaded together. "
            f"`{new.name}` is kept: upload the matching {'estimates' if new.kind == 'video' else 'video'} and the pair "
            f"loads; until then the clip in use ({n_loaded} frames) stays as it is. Fix: ")
    if abs(dv - de) <= 1.5 / min(fv, fe) and abs(fv - fe) > 0.01:
        text += (f"both last {dv:.2f} s, so the estimates were made at {fe:g} fps: resample the video to that rate "
                 f"(`ffmpeg -i {vid.name} -r {fe:g} out.mp4`) and upload it, or estimate again from this video.")
    elif nv > ne:
        text += (f"the video is {nv - ne} frames longer: if the estimates cover its start, trim it to {ne} frames "
                 f"(`ffmpeg -i {vid.name} -frames:v {ne} out.mp4`); else make estimates from this video "
                 f"(`diffphy estimate {vid.name} --out est.npz`).")
    else:
        text += (f"the estimates have {ne - nv} frames more than the video: upload the video they were made from "
                 f"({ne} frames), or make estimates from `{vid.name}` (`diffphy estimate {vid.name} --out est.npz`).")
    return text


def load_any_estimates(path: Path):
    """Estimates from any format the importers read: our .npz first, then each importer."""
    if path.suffix == ".npz":
        try:
            return estimates_mod.load(path)
        except InputError as first:
            try:
                from diffphy_core.importers import mediapipe_video

                return mediapipe_video.load_mediapipe_npz(path)
            except (InputError, ImportError, KeyError):
                raise first from None
    if path.suffix == ".json":
        raise InputError(path, "COCO/OpenPose JSON needs the video's fps and size.",
                         "convert it with `diffphy import coco17 FILE.json --fps F --width W --height H --out est.npz` "
                         "(OpenPose: `diffphy import openpose FOLDER ...`) and upload the .npz.")
    raise InputError(path, f"unknown estimates format '{path.suffix}'.",
                     "upload a DiffPhy estimates .npz (see README 'Formats'), or make one with `diffphy estimate VIDEO --out est.npz` / `diffphy import FORMAT FILE --out est.npz`.")
