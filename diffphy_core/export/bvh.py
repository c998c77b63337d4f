"""BVH export of a track on our skeleton (pelvis root, 16 joints), y up, metres.

Axes: BVH (X, Y, Z) = our world's (y, z, x), i.e. Y up, the character faces +Z, +X is its left —
what Blender's BVH importer (forward -Z, up Y) turns back into a z-up scene: Blender (X, Y, Z) =
our (y, -x, z), upright and facing Blender's front view (-Y); a rotation, never a mirror. Channels: root
`Xposition Yposition Zposition Zrotation Xrotation Yrotation`, joints `Zrotation Xrotation Yrotation`,
degrees; a joint's local rotation is R = Rz(z) Rx(x) Ry(y) (the channel order, applied to column
vectors), as the BVH convention and Blender read it. Root position channels are the pelvis
position in the world (they replace the root OFFSET, which holds the standing rest height).
OFFSETs are the personalised bone offsets in metres. Leaves end in an End Site at the body's
farthest landmark (or capsule end when it has none), e.g. the head top, the toes, the hand tip.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from .. import skeleton
from .frames import quat_to_yup, sample_track, vec_to_yup

if TYPE_CHECKING:
    from ..body import BodyShape
    from ..result import ReconstructionResult

ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
#: scipy's intrinsic sequence whose angles fill the Zrotation Xrotation Yrotation channels
_EULER_SEQ = "ZXY"


def _children() -> dict[str, list[str]]:
    ch = {b: [] for b in skeleton.BODIES}
    for b in skeleton.BODIES[1:]:
        ch[skeleton.PARENT[b]].append(b)
    return ch


def dfs_order() -> list[str]:
    """Bodies in the order their joints appear in the HIERARCHY (and their channels in MOTION)."""
    ch = _children()
    out, stack = [], [skeleton.ROOT]
    while stack:
        b = stack.pop()
        out.append(b)
        stack.extend(reversed(ch[b]))
    return out


def end_site_m(shape: BodyShape, body_index: int) -> np.ndarray:
    """Tip of a leaf body in its own frame (z-up, m): farthest landmark, else farthest capsule end."""
    lm = shape.landmark_offsets_m[skeleton.LANDMARK_BODY_INDEX == body_index]
    d = np.linalg.norm(lm, axis=-1) if len(lm) else np.zeros(0)
    if d.size and d.max() > 0.01:
        return lm[int(np.argmax(d))]
    ft = shape.capsule_fromto_m[shape.capsule_body == body_index].reshape(-1, 3)
    return ft[int(np.argmax(np.linalg.norm(ft, axis=-1)))]


def euler_zxy_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) rotations -> (N, 3) angles (deg) for channels Zrotation Xrotation Yrotation, unwrapped
    over time so players interpolating channels never spin the long way round."""
    xyzw = np.asarray(q_wxyz)[..., [1, 2, 3, 0]]
    ang = Rotation.from_quat(xyzw).as_euler(_EULER_SEQ, degrees=False)
    return np.degrees(np.unwrap(ang, axis=0))


def export_bvh(result: ReconstructionResult, path: Path | str, source: str = "physics", fps: float | None = None) -> list[Path]:
    """Write `path` (.bvh). Returns [path]."""
    path = Path(path)
    tr = sample_track(result, source, fps)
    shape = result.body
    children = _children()
    order = dfs_order()
    index = {b: i for i, b in enumerate(skeleton.BODIES)}

    lines = ["HIERARCHY"]

    def write(b: str, depth: int) -> None:
        ind = "  " * depth
        i = index[b]
        off = vec_to_yup(shape.offsets_m[i])
        lines.append(f"{ind}{'ROOT' if i == 0 else 'JOINT'} {b}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        chans = ROOT_CHANNELS if i == 0 else JOINT_CHANNELS
        lines.append(f"{ind}  CHANNELS {len(chans)} {' '.join(chans)}")
        for c in children[b]:
            write(c, depth + 1)
        if not children[b]:
            tip = vec_to_yup(end_site_m(shape, i))
            lines.extend([f"{ind}  End Site", f"{ind}  {{",
                          f"{ind}    OFFSET {tip[0]:.6f} {tip[1]:.6f} {tip[2]:.6f}", f"{ind}  }}"])
        lines.append(f"{ind}}}")

    write(skeleton.ROOT, 0)

    # local rotations of every body (root: world rotation), converted to y-up axes
    local = np.concatenate([tr.root_quat[:, None], tr.joint_quats], 1)  # (N, 17, 4) BODIES order
    local_yup = quat_to_yup(local)
    cols = [vec_to_yup(tr.root_pos_m)]
    for b in order:
        cols.append(euler_zxy_deg(local_yup[:, index[b]]))
    motion = np.concatenate(cols, 1)
    lines += ["MOTION", f"Frames: {tr.n_frames}", f"Frame Time: {1.0 / tr.fps:.8f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return [path]
