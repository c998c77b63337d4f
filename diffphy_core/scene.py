"""Scene: the ground plane (as the camera-to-world transform) and static boxes, in the world frame.

World: z up, ground at z = 0, metres. The ground plane is stored as `world_from_camera`, the rigid
transform that takes camera-frame points (OpenCV axes) into the world (paper eq. 1's T_g).
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np


@dataclasses.dataclass
class Box:
    """A static box: centre (m, world), orientation (w-x-y-z), half extents (m)."""

    center_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    half_size_m: tuple[float, float, float] = (0.2, 0.2, 0.2)
    name: str = "box"

    def validate(self) -> None:
        from .errors import InputError

        if not (np.all(np.isfinite(self.center_m)) and np.all(np.isfinite(self.quat_wxyz))):
            raise InputError(None, f"box '{self.name}' has a non-finite pose.", "enter finite numbers.", "center_m")
        if np.any(np.asarray(self.half_size_m) <= 0.005) or np.any(np.asarray(self.half_size_m) > 20):
            raise InputError(None, f"box '{self.name}' half sizes must be between 5 mm and 20 m, found {self.half_size_m}.",
                             "enter sizes in metres.", "half_size_m")


@dataclasses.dataclass
class Scene:
    """Ground (camera -> world transform, 4x4) + boxes + ground friction."""

    world_from_camera: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    boxes: list[Box] = dataclasses.field(default_factory=list)
    friction: float = 0.8

    def to_json(self) -> str:
        return json.dumps({
            "world_from_camera": np.asarray(self.world_from_camera).tolist(),
            "boxes": [dataclasses.asdict(b) for b in self.boxes],
            "friction": self.friction,
        })

    @staticmethod
    def from_json(s: str) -> "Scene":
        d = json.loads(s)
        return Scene(world_from_camera=np.asarray(d["world_from_camera"], np.float64),
                     boxes=[Box(**{k: tuple(v) if isinstance(v, list) else v for k, v in b.items()}) for b in d.get("boxes", [])],
                     friction=float(d.get("friction", 0.8)))

    @property
    def camera_from_world(self) -> np.ndarray:
        from .camera import invert_transform

        return invert_transform(np.asarray(self.world_from_camera))
