"""What the studio shows (frozen model outputs) and what the user is doing (mutable UI state).

Callbacks only change `UiState` (set flags, store requests); the main loop reads the flags and
updates the scene, so no callback ever blocks on drawing or on the core.
"""
from __future__ import annotations

import dataclasses
import threading

import numpy as np

from diffphy_core.body import BodyShape
from diffphy_core.estimates import KinematicEstimates


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Model outputs for display. T frames; world frame (z up, m); qpos layout of result.py."""

    est: KinematicEstimates
    body: BodyShape
    world_from_camera: np.ndarray  # (4, 4) the ground the tracks below are expressed in
    estimated_world_from_camera: np.ndarray  # (4, 4) the pipeline's own ground estimate
    kin_qpos: np.ndarray  # (T, 71)
    kin_landmarks: np.ndarray  # (T, 22, 3)
    phys_qpos: np.ndarray | None = None  # (T, 71) after a run (or the streamed best so far)
    phys_landmarks: np.ndarray | None = None  # (T, 22, 3)
    result: object | None = None  # ReconstructionResult shown (the last complete run's, else a cancelled one's)
    result_start: int = 0  # clip frame of the result's first frame (a run over a time range)
    reference: KinematicEstimates | None = None  # ground truth of the clip (3D joints, camera frame), if any
    warnings: tuple = ()  # plausibility.PlausibilityWarning of the clip and its prepared setup
    placement: str = "keypoints"  # how kin_qpos was placed (Settings.placement)

    @property
    def n_frames(self) -> int:
        return int(self.kin_qpos.shape[0])


@dataclasses.dataclass
class RunStatus:
    """Progress of the background reconstruction, written by the worker thread."""

    running: bool = False
    window: int = 0
    n_windows: int = 0
    basin: int = 0
    iteration: int = 0
    loss: float = float("nan")
    best_loss: float = float("nan")
    loss_history: list = dataclasses.field(default_factory=list)
    updates: int = 0  # progress callbacks received in this run
    elapsed_s: float = float("nan")  # wall time of the last finished run (the core's reconstruct call)
    message: str = ""
    error: str | None = None
    cancelled: bool = False  # the last finished run was cancelled
    first_frame: int = 0  # clip frame of the run's first frame (a time range)
    window_starts: list = dataclasses.field(default_factory=list)  # clip frame where each window starts
    window_frames: int = 0  # frames of each window after its first


@dataclasses.dataclass
class UiState:
    frame: int = 0
    playing: bool = False
    fps: float = 30.0
    show_kin: bool = True
    show_phys: bool = True
    show_keypoints: bool = True
    side_by_side: bool = False
    selected_box: int | None = None
    #: while a run is live the timeline jumps to the window being optimised, until the user moves
    #: the slider (or plays): then the user's frame is theirs
    follow_run: bool = False
    # flags read (and cleared) by the main loop
    frame_dirty: bool = True
    scene_dirty: bool = True  # ground, boxes, camera frustum
    body_dirty: bool = True  # body shape changed: rebuild the capsule meshes
    plots_dirty: bool = True
    run: RunStatus = dataclasses.field(default_factory=RunStatus)
    lock: threading.RLock = dataclasses.field(default_factory=threading.RLock)
