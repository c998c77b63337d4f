"""Session: the inputs, the user's edits and the results of one reconstruction project.

A project is a folder:

    session.json            edits + undo/redo history + names of the files below
    inputs/<video>          copy of the video (optional)
    inputs/<estimates>.npz  copy of the kinematic estimates
    inputs/<reference>.npz  ground truth of the clip (optional: 3D joints, camera frame; the demo has one)
    results/result.npz      the latest reconstruction (optional)

Every edit goes through `Session.edit`, which pushes the previous edits onto the undo stack and
writes session.json atomically (temp file in the same folder, fsync, os.replace), so a crash or a
SIGKILL at any moment leaves either the old or the new file, never half of one.
"""
from __future__ import annotations

import copy
import dataclasses
import filecmp
import json
import os
import re
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from .atomic import write_atomic as _write_atomic
from .errors import InputError
from .scene import Box, Scene

if TYPE_CHECKING:
    from .estimates import KinematicEstimates
    from .result import ReconstructionResult

SESSION_FILE = "session.json"
FORMAT_VERSION = 1
#: undo entries kept (older ones are dropped; each is a few kB of JSON)
MAX_HISTORY = 200


@dataclasses.dataclass
class Edits:
    """Everything the user can change. Units: metres, kilograms; frames are video frame indices.

    world_from_camera None means "not set by the user": the pipeline estimates the ground.
    settings holds overrides of optimize.Settings fields by name (only the ones the user changed).
    """

    world_from_camera: list[list[float]] | None = None  # (4, 4) camera -> world
    boxes: list[Box] = dataclasses.field(default_factory=list)
    bad_frames: list[int] = dataclasses.field(default_factory=list)  # sorted, unique
    height_m: float | None = None
    mass_kg: float | None = None
    settings: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"world_from_camera": self.world_from_camera,
                "boxes": [dataclasses.asdict(b) for b in self.boxes],
                "bad_frames": list(self.bad_frames), "height_m": self.height_m,
                "mass_kg": self.mass_kg, "settings": dict(self.settings)}

    @staticmethod
    def from_dict(d: dict) -> "Edits":
        boxes = [Box(**{k: tuple(v) if isinstance(v, list) else v for k, v in b.items()})
                 for b in d.get("boxes", [])]
        return Edits(world_from_camera=d.get("world_from_camera"), boxes=boxes,
                     bad_frames=[int(f) for f in d.get("bad_frames", [])],
                     height_m=d.get("height_m"), mass_kg=d.get("mass_kg"),
                     settings=dict(d.get("settings", {})))


def safe_filename(name: str, default: str = "upload") -> str:
    """A file name that cannot leave the folder it is joined to.

    Keeps only the last path component of an uploaded name (either slash), replaces anything but
    letters, digits, '.', '_' and '-' by '_', strips leading dots (no hidden files, no '..') and
    bounds the length to 100 characters.
    """
    base = re.split(r"[\\/]", str(name))[-1]
    base = re.sub(r"[^A-Za-z0-9._-]", "_", base).lstrip(".")
    base = base[-100:]
    return base or default


class Session:
    """One project folder. Mutate only through the methods below (each autosaves)."""

    def __init__(self, folder: Path, estimates_name: str | None, video_name: str | None,
                 edits: Edits, result_name: str | None = None,
                 undo: list[tuple[str, Edits]] | None = None, redo: list[tuple[str, Edits]] | None = None,
                 reference_name: str | None = None):
        self.folder = Path(folder)
        self.estimates_name = estimates_name
        self.video_name = video_name
        self.edits = edits
        self.result_name = result_name
        self.reference_name = reference_name
        self._undo: list[tuple[str, Edits]] = undo or []
        self._redo: list[tuple[str, Edits]] = redo or []
        #: called after every change with the edit's label (the studio redraws from it)
        self.listeners: list[Callable[[str], None]] = []

    # ------------------------------------------------------------ create / open / save
    @staticmethod
    def create(folder: Path | str, estimates_path: Path | str | None = None, video_path: Path | str | None = None,
               reference_path: Path | str | None = None) -> "Session":
        """Start a project in `folder` (created if missing) with copies of the inputs (and of the
        clip's ground truth, when there is one)."""
        folder = Path(folder)
        if (folder / SESSION_FILE).exists():
            raise InputError(folder / SESSION_FILE, "a project already exists here.",
                             "open it with --project, or choose another folder.")
        folder.mkdir(parents=True, exist_ok=True)
        s = Session(folder, None, None, Edits())
        if estimates_path is not None:
            s.estimates_name = s._copy_input(Path(estimates_path))
        if video_path is not None:
            s.video_name = s._copy_input(Path(video_path))
        if reference_path is not None:
            s.reference_name = s._copy_input(Path(reference_path))
        s.save()
        return s

    @staticmethod
    def open(folder: Path | str) -> "Session":
        """Restore a project written by `save` (edits, history, inputs, result)."""
        folder = Path(folder)
        path = folder / SESSION_FILE
        if not path.exists():
            raise InputError(path, "no project here (session.json missing).",
                             "pass a folder made by the studio, or start one with --video/--estimates.")
        try:
            d = json.loads(path.read_text())
            edits = Edits.from_dict(d["edits"])
            undo = [(lbl, Edits.from_dict(e)) for lbl, e in d.get("undo", [])]
            redo = [(lbl, Edits.from_dict(e)) for lbl, e in d.get("redo", [])]
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(path, f"is not a valid project file ({type(e).__name__}: {e}).",
                             "restore it from a backup or start a new project.", "edits") from None
        s = Session(folder, d.get("estimates"), d.get("video"), edits, d.get("result"), undo, redo,
                    d.get("reference"))
        for name in (s.estimates_name, s.video_name, s.result_name, s.reference_name):
            if name is not None:
                s._inside(name)
        return s

    @staticmethod
    def open_or_create(folder: Path | str, estimates_path: Path | str | None = None,
                       video_path: Path | str | None = None, reference_path: Path | str | None = None) -> "Session":
        folder = Path(folder)
        if (folder / SESSION_FILE).exists():
            return Session.open(folder)
        return Session.create(folder, estimates_path, video_path, reference_path)

    def to_dict(self) -> dict:
        return {"format_version": FORMAT_VERSION, "estimates": self.estimates_name,
                "video": self.video_name, "result": self.result_name, "reference": self.reference_name,
                "edits": self.edits.to_dict(),
                "undo": [[lbl, e.to_dict()] for lbl, e in self._undo],
                "redo": [[lbl, e.to_dict()] for lbl, e in self._redo]}

    def save(self) -> None:
        _write_atomic(self.folder / SESSION_FILE, json.dumps(self.to_dict(), indent=1).encode())

    # ------------------------------------------------------------ paths
    def _inside(self, relname: str) -> Path:
        """Resolve a stored relative name, refusing anything that leaves the project folder."""
        p = (self.folder / relname).resolve()
        root = self.folder.resolve()
        if root != p and root not in p.parents:
            raise InputError(self.folder / SESSION_FILE, f"names a file outside the project: {relname!r}.",
                             "keep inputs inside the project folder.", "inputs")
        return p

    @property
    def estimates_path(self) -> Path | None:
        return None if self.estimates_name is None else self._inside(self.estimates_name)

    @property
    def video_path(self) -> Path | None:
        return None if self.video_name is None else self._inside(self.video_name)

    @property
    def result_path(self) -> Path | None:
        return None if self.result_name is None else self._inside(self.result_name)

    @property
    def reference_path(self) -> Path | None:
        return None if self.reference_name is None else self._inside(self.reference_name)

    def _copy_input(self, src: Path) -> str:
        if not src.exists():
            raise InputError(src, "file not found.", "check the path.")
        name = safe_filename(src.name)
        rel = f"inputs/{name}"
        dst = self._inside(rel)
        # an upload named like the clip in use (every demo is video.mp4 + estimates.npz) must not
        # overwrite it: `restore` after a failed switch has to find the old file as it was
        stem, dot, ext = name.rpartition(".") if "." in name else (name, "", "")
        k = 1
        while (rel in (self.estimates_name, self.video_name, self.reference_name) and dst != src.resolve()
               and dst.exists() and not filecmp.cmp(src, dst, shallow=False)):
            k += 1
            rel = f"inputs/{stem}_{k}{dot}{ext}"
            dst = self._inside(rel)
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.resolve() != dst:
            tmp = dst.with_name("." + dst.name + ".part")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        return rel

    def store_upload(self, name: str, content: bytes, max_bytes: int) -> Path:
        """Write uploaded bytes under inputs/uploads/ with a sanitised name; returns the path.

        The file is not yet an input: call `set_inputs` once it has been validated.
        """
        if len(content) > max_bytes:
            raise InputError(name, f"is {len(content) / 1e6:.1f} MB, over the upload limit of {max_bytes / 1e6:.1f} MB.",
                             "trim the file, or restart the studio with a larger --max-upload-mb.")
        dst = self._inside(f"inputs/uploads/{safe_filename(name)}")
        dst.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(dst, content)
        return dst

    def set_inputs(self, estimates_path: Path | str | None = None, video_path: Path | str | None = None) -> None:
        """Replace the inputs (already validated by the caller). Edits that refer to frames
        (bad frames), the result and the ground truth no longer apply, so they are cleared; history
        is cleared too."""
        if estimates_path is not None:
            self.estimates_name = self._copy_input(Path(estimates_path))
        if video_path is not None:
            self.video_name = self._copy_input(Path(video_path))
        self.edits = Edits(boxes=self.edits.boxes, height_m=self.edits.height_m,
                           mass_kg=self.edits.mass_kg, settings=self.edits.settings)
        self.result_name = None
        self.reference_name = None
        self._undo.clear()
        self._redo.clear()
        self._changed("inputs")

    def set_reference(self, reference_path: Path | str | None) -> None:
        """Attach the clip's ground truth (a KinematicEstimates .npz of the same frames; the
        caller validates it) for the metrics' MPJPE rows; None detaches it."""
        self.reference_name = None if reference_path is None else self._copy_input(Path(reference_path))
        self._changed("reference")

    def snapshot(self) -> dict:
        """Everything `restore` needs to undo a failed input replacement."""
        return copy.deepcopy({"estimates": self.estimates_name, "video": self.video_name,
                              "result": self.result_name, "reference": self.reference_name, "edits": self.edits,
                              "undo": self._undo, "redo": self._redo})

    def restore(self, snap: dict) -> None:
        self.estimates_name, self.video_name, self.result_name = snap["estimates"], snap["video"], snap["result"]
        self.reference_name = snap.get("reference")
        self.edits, self._undo, self._redo = snap["edits"], snap["undo"], snap["redo"]
        self._changed("restore")

    # ------------------------------------------------------------ edits (undoable)
    def edit(self, label: str, change: Callable[[Edits], None]) -> None:
        """Apply `change` to a copy of the edits; keep the old ones for undo; autosave."""
        new = copy.deepcopy(self.edits)
        change(new)
        if new == self.edits:
            return
        self._undo.append((label, self.edits))
        del self._undo[:-MAX_HISTORY]
        self._redo.clear()
        self.edits = new
        self._changed(label)

    def undo(self) -> str | None:
        """Revert the last edit; returns its label (None when there is nothing to undo)."""
        if not self._undo:
            return None
        label, prev = self._undo.pop()
        self._redo.append((label, self.edits))
        self.edits = prev
        self._changed("undo " + label)
        return label

    def redo(self) -> str | None:
        if not self._redo:
            return None
        label, nxt = self._redo.pop()
        self._undo.append((label, self.edits))
        self.edits = nxt
        self._changed("redo " + label)
        return label

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def _changed(self, label: str) -> None:
        self.save()
        for cb in list(self.listeners):
            cb(label)

    # convenience edits -------------------------------------------------------
    def set_ground(self, world_from_camera: np.ndarray) -> None:
        T = np.asarray(world_from_camera, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(None, "the ground transform must be a finite 4x4 matrix.", "enter finite numbers.",
                             "world_from_camera")
        self.edit("ground", lambda e: setattr(e, "world_from_camera", T.tolist()))

    def add_box(self, box: Box) -> int:
        box.validate()
        self.edit("add box", lambda e: e.boxes.append(box))
        return len(self.edits.boxes) - 1

    def update_box(self, index: int, box: Box) -> None:
        box.validate()
        self._check_box(index)

        def change(e: Edits) -> None:
            e.boxes[index] = box

        self.edit("move box", change)

    def delete_box(self, index: int) -> None:
        self._check_box(index)
        self.edit("delete box", lambda e: e.boxes.pop(index))

    def _check_box(self, index: int) -> None:
        if not 0 <= index < len(self.edits.boxes):
            raise InputError(None, f"there is no box {index} (have {len(self.edits.boxes)}).",
                             "select an existing box.", "boxes")

    def set_bad_frames(self, first: int, last: int, bad: bool = True) -> None:
        """Mark (bad=True) or clear frames first..last inclusive."""
        lo, hi = sorted((int(first), int(last)))

        def change(e: Edits) -> None:
            s = set(e.bad_frames)
            rng = set(range(lo, hi + 1))
            e.bad_frames = sorted(s | rng if bad else s - rng)

        self.edit("bad frames", change)

    def set_body(self, height_m: float | None, mass_kg: float | None) -> None:
        if height_m is not None and not 0.5 <= height_m <= 2.5:
            raise InputError(None, f"height must be between 0.5 and 2.5 m, found {height_m}.",
                             "enter the height in metres.", "height_m")
        if mass_kg is not None and not 10 <= mass_kg <= 300:
            raise InputError(None, f"mass must be between 10 and 300 kg, found {mass_kg}.",
                             "enter the mass in kilograms.", "mass_kg")

        def change(e: Edits) -> None:
            e.height_m = None if height_m is None else float(height_m)
            e.mass_kg = None if mass_kg is None else float(mass_kg)

        self.edit("body", change)

    def set_settings(self, **overrides) -> None:
        self.edit("settings", lambda e: e.settings.update(overrides))

    # ------------------------------------------------------------ derived
    def scene(self, estimated_world_from_camera: np.ndarray | None = None) -> Scene:
        """The scene for the pipeline: the user's ground if set, else the given estimate."""
        T = self.edits.world_from_camera
        if T is None:
            T = np.eye(4) if estimated_world_from_camera is None else estimated_world_from_camera
        return Scene(world_from_camera=np.asarray(T, np.float64), boxes=copy.deepcopy(self.edits.boxes))

    def bad_mask(self, n_frames: int) -> np.ndarray:
        m = np.zeros(n_frames, bool)
        f = np.asarray([i for i in self.edits.bad_frames if 0 <= i < n_frames], np.int64)
        m[f] = True
        return m

    def load_estimates(self) -> KinematicEstimates:
        """The estimates with the user's bad frames merged into `bad_frames`."""
        from . import estimates

        if self.estimates_path is None:
            raise InputError(self.folder, "the project has no estimates.", "upload or pass --estimates.")
        est = estimates.load(self.estimates_path)
        user = self.bad_mask(est.n_frames)
        est.bad_frames = user if est.bad_frames is None else (est.bad_frames | user)
        return est

    def set_result(self, result: ReconstructionResult) -> Path:
        """Save a ReconstructionResult into results/ and remember it."""
        rel = "results/result.npz"
        p = self._inside(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        result.save(p)
        self.result_name = rel
        self._changed("result")
        return p

    def load_reference(self) -> KinematicEstimates | None:
        """The clip's ground truth (KinematicEstimates), or None when the project has none."""
        from . import estimates

        p = self.reference_path
        return None if p is None or not p.exists() else estimates.load(p)

    def load_result(self) -> ReconstructionResult | None:
        from .result import ReconstructionResult

        p = self.result_path
        return None if p is None or not p.exists() else ReconstructionResult.load(p)
