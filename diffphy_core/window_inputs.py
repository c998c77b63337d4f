"""What the compiled window loss (optimize.WindowKernel) takes: the window's arguments, the
setup's model constants and the layout of its decision vector.

WindowArgs and ModelConstants are registered JAX pytrees (named fields; jit, vmap and grad see
their leaves in field order), so a batch of windows is a WindowArgs of stacked arrays and vmap's
in_axes name whole arguments: `in_axes=(0, 0, None)` maps x and every field of the args over
their leading axis and shares the constants.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from . import skeleton

#: variables of the initial-state offsets: dq (root position 3 m, root rotation 3 rad, joint
#: rotations 16 x 3 rad) and dv (qvel offsets, 54)
N_DQ = 3 + 3 + 3 * skeleton.N_JOINTS
N_DV = N_DQ
N_INIT = N_DQ + N_DV


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WindowArgs:
    """One window's per-window loss arguments (optimize._window_args); stacked over windows, every
    field gains a leading axis (W, ...)."""

    base_q0: object  # (71,) qpos the initial-state offsets dq apply to (kinematic pose or predecessor's state)
    base_v0: object  # (54,) qvel the offsets dv apply to
    free_init: object  # () 1.0: the initial state is a variable (first window, soft joins); 0.0: fixed
    kin_q: object  # (F+1, 71) the window's kinematic qpos per frame
    keypoints_2d: object  # (F+1, L, 2) px, NaN where undetected
    confidence: object  # (F+1, L) in [0, 1]
    mask: object  # (F+1,) 1.0 on good frames, 0.0 on bad ones (excluded from L_i and L_j)
    join_weight: object  # () weight of the soft-join penalty on dq, dv (1.0 for a soft join, else 0.0)
    # (16, 3) rad: the PD target (rotation vectors) the predecessor left the joints at the window's
    # first frame; with pin_target 1.0 the window's first knot is that target, so the targets run on
    # without a step at the join (0.0: the first window, and the windows searched together)
    start_target: object
    pin_target: object  # () 1.0 or 0.0
    # (2, L, 3) m: the simulated landmarks of the two frames before the window's first, which the
    # jerk term L_v reads where prev_weight is 1.0 (a window after the first in sequential mode), so
    # the motion's jerk across a join costs as it does inside a window (0.0: zeros, unread)
    prev_landmarks_m: object
    prev_weight: object  # () 1.0 or 0.0

    @staticmethod
    def stack(windows: list[WindowArgs]) -> WindowArgs:
        """The windows' arguments stacked field by field (numpy): each field (W, ...)."""
        return jax.tree_util.tree_map(lambda *a: np.stack(a), *windows)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ModelConstants:
    """What a setup's person and camera put into the window loss (WindowKernel.model_constants):
    traced arguments, not baked-in constants, so another body reuses the compiled program."""

    mx: object  # mjx.Model: the MJX model's numbers (capsule sizes, masses, inertias, ...)
    offsets_m: object  # (17, 3) m, each body's origin relative to its parent's (body.BodyShape.offsets_m)
    landmark_offsets_m: object  # (L, 3) m, each landmark in its body's frame
    camera_from_world: object  # (4, 4) rigid transform, m
    intrinsics: object  # (4,) px: fx, fy, cx, cy
    foot_body: object  # (C,) int, body index of each foot capsule (the points of L_s)
    foot_fromto_m: object  # (C, 6) m, the foot capsules' end points in their body's frame
    foot_radius_m: object  # (C,) m


@dataclasses.dataclass(frozen=True)
class DecisionLayout:
    """The decision vector x of a window of F frames after its first: PD-target offsets per frame
    (knots) then the initial-state offsets (dq, dv)."""

    frames: int  # F

    @property
    def n_knot(self) -> int:
        """(F+1) x 16 x 3 knot variables."""
        return (self.frames + 1) * 3 * skeleton.N_JOINTS

    @property
    def n_vars(self) -> int:
        return self.n_knot + N_INIT

    @property
    def knot_slice(self) -> slice:
        """x[knot_slice]: the knots, flat."""
        return slice(0, self.n_knot)

    @property
    def init_slice(self) -> slice:
        """x[init_slice]: the initial-state offsets (dq, dv), N_INIT."""
        return slice(self.n_knot, self.n_vars)

    def knots(self, x: np.ndarray | jax.Array) -> np.ndarray | jax.Array:
        """(F+1, 16, 3) rad, PD-target offsets at each frame (rotation vectors) from the kinematic
        joint rotations."""
        return x[self.knot_slice].reshape(self.frames + 1, skeleton.N_JOINTS, 3)

    def initial_offsets(self, x: np.ndarray | jax.Array, scale: float | jax.Array = 1.0,
                        ) -> tuple[np.ndarray | jax.Array, np.ndarray | jax.Array]:
        """(dq (54,), dv (54,)) of x, times scale (WindowArgs.free_init): dq = root position m,
        root rotation vector rad, joint rotation vectors rad (16 x 3); dv = qvel offsets."""
        xi = x[self.init_slice] * scale
        return xi[:N_DQ], xi[N_DQ:]


@dataclasses.dataclass
class WindowPlan:
    """How a clip is cut into windows (optimize.plan_windows)."""

    steps_per_frame: int
    dt_s: float  # simulation step, s
    frames: int  # F: frames per window after its first
    starts: list[int]  # first frame of each window
