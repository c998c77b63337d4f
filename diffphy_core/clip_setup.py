"""The prepared clip: what the optimiser needs of one clip, in the world frame (`pipeline.prepare`
makes it; optimize, parallel and plausibility read it)."""
from __future__ import annotations

import dataclasses

import numpy as np

from . import body as body_mod
from .scene import Scene


@dataclasses.dataclass
class Setup:
    """Everything the optimiser needs, in the world frame (z up, metres)."""

    fps: float
    body: body_mod.BodyShape
    scene: Scene
    intrinsics: np.ndarray  # (4,) px
    image_size: tuple[int, int]
    kin_qpos_frames: np.ndarray  # (T, 71) retargeted kinematic poses, world
    kin_qvel_frames: np.ndarray  # (T, 54) their finite-difference velocities
    kin_landmarks_world: np.ndarray  # (T, 22, 3)
    keypoints_2d: np.ndarray  # (T, 22, 2) px, NaN where undetected
    confidence: np.ndarray  # (T, 22) in [0, 1]
    bad_frames: np.ndarray  # (T,) bool: excluded from L_i and L_j
    #: where the ground's tilt came from: "given" (the caller's scene), "video" (the vertical lines
    #: of the video, image_vertical) or "feet" (the body's still contacts, ground.estimate_ground)
    ground_from: str = "given"
    ground_note: str = ""  # e.g. how many line segments made the video's vertical
    #: (T,) bool: frames whose left and right labels the estimator exchanged and prepare exchanged
    #: back (side_swaps); None: not looked for
    swapped_frames: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.kin_qpos_frames.shape[0])
