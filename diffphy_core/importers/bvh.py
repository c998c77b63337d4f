"""BVH motion capture: a small parser (HIERARCHY / MOTION, any channel order, 3 or 6 channels per
joint), forward kinematics, units, Y-up -> our z-up world, our 22 landmarks, and the "clean mocap"
estimates seen by a virtual camera (the accuracy benchmark's input).

Forward kinematics: a joint's local translation is its OFFSET, or, if it has position channels,
those channels (they replace the OFFSET, as in the Bandai Namco files where every joint has 6
channels); its local rotation is the product of its rotation channels' axis rotations in the order
listed (e.g. "Zrotation Yrotation Xrotation" -> Rz @ Ry @ Rx), degrees. World:
R_j = R_parent @ R_local, p_j = p_parent + R_parent @ t_local.

World axes: BVH is Y up; ours is z up, x/y horizontal: (x, y, z)_bvh -> (x, -z, y) (a +90 degree
rotation about x, so right-handedness is kept).

Units (`unit`): "m", "cm", "mm", "in", "ft", "cmu" (the CMU cgspeed conversion: 1 unit = 0.056444 m)
or a number (metres per unit). Without it, the subject's standing height H in file units decides
(`infer_unit`): H is the larger of the 95th percentile over frames of head top (head where there is
no head top) minus the lowest foot point, and the median of the head-thorax-pelvis-hip-knee-ankle
chain (pose-independent: it still sees a subject who never stands up, or a Z-up file). Each unit
turns H into a height in metres, scored by its distance from the middle of 1.0-2.2 m (adults and
children) on a log scale, 1 at the edges of that range; the closest reading wins. No reading within
1.25 (about 0.9-2.4 m), or a second one within 1.25 and within 0.3 of the best (e.g. 39 units: 2.2 m
in CMU units or 0.99 m in inches), raises InputError naming the readings and asking for `unit`.
Without a mapping (`unit_scale(motion)` on an unknown skeleton) H is the 95th percentile of the
whole skeleton's vertical extent.

Joint names (`detect_mapping`): a joint's name is compared without any prefix up to a ':' or '|'
("mixamorig:LeftArm"), without a leading 3ds Max "Bip01 "/"Bip001 ", ignoring case and the
separators _ - . and space, and with its side read from a Left/Right/L/R prefix or suffix
("LeftUpLeg", "UpLeg_L", "L UpLeg", "l_upleg", "UpLegLeft", "LThigh" all read as left "upleg"/
"thigh"). Failing every table, a prefix common to all joints ("Character1_", "mixamorig" without a
colon) is dropped and the tables are tried again. `NAME_TABLES` lists, per naming family, the
names each landmark may have (first present wins; sided landmarks without their side):

| landmark   | cmu: CMU (cgspeed), SFU, Mixamo, Truebones | cmu_original: CMU original, Xsens MVN BVH | bandai (also Unity humanoid) | biped: 3ds Max | rokoko_xsens: Rokoko, Xsens segments |
|------------|-----------------|----------------|------------|-----------|-------------------------|
| hip        | UpLeg           | Hip            | UpperLeg   | Thigh     | UpperLeg, Thigh, UpLeg  |
| knee       | Leg             | Knee           | LowerLeg   | Calf      | LowerLeg, Shin, Calf, Leg |
| ankle      | Foot            | Ankle          | Foot       | Foot      | Foot                    |
| toe        | ToeBase, Toe, Toes | Toe, ToeBase | Toes       | Toe0, Toe | Toe, Toes, ToeBase      |
| shoulder   | Arm             | Shoulder       | UpperArm   | UpperArm  | UpperArm, Arm           |
| elbow      | ForeArm         | Elbow          | LowerArm   | Forearm   | LowerArm, ForeArm       |
| wrist      | Hand            | Wrist          | Hand       | Hand      | Hand                    |
| spine      | Spine           | Chest, Spine   | Spine      | Spine     | L3, T12, Spine, Spine1, Chest |
| thorax     | Neck            | lowerneck, Neck | Neck      | Neck      | Neck                    |
| head       | Head            | Head           | Head       | Head      | Head                    |
| head_top   | HeadTop_End, HeadTop, Head_End, HeadEnd, end site of Head | end site of Head | (zero end site) | HeadNub | HeadTop_End, Head_End, end site of Head |

Toes fall back to the foot's end site where a skeleton has no toe joint. The tables are tried in
that order and the first that names every required landmark on both sides wins (the same word
means different joints across families: "LeftShoulder" is the collar bone for MotionBuilder names
and the shoulder joint for the CMU originals, so a family is only taken whole). pelvis is the mean
of the two hips in every family; head is the mean of Head and the head top where the head top
stands off the Head joint (CMU), else Head (Bandai's head end site has zero offset). CMU's
original names map to the same joints as its cgspeed conversion (LeftHip = LeftUpLeg, Chest =
Spine, lowerneck = Neck, LeftShoulder = LeftArm...).

Heels (in none of these skeletons) are placed where our default body has them relative to the foot:
with d = toe - ankle and n the shin direction (ankle - knee) made orthogonal to d, heel = ankle +
a d/|d| + b n/|n|, (a, b) being our rest heel offset in that basis (exact for our rest pose; it
ignores foot roll about d). Landmarks without a source are NaN (confidence 0 in estimates).
Other skeletons: pass `mapping` {landmark: [joint names]} (CLI: --bvh-map pelvis=Hips,l_hip=LHip,...);
its names are matched like the tables' (prefix, case and separators aside) when not found as given.
"""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from .. import camera, skeleton
from ..errors import InputError
from ..estimates import KinematicEstimates

CMU_UNIT_M = 0.056444
UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048, "cmu": CMU_UNIT_M}
UNIT_ALIASES = {"inch": "in", "inches": "in", "foot": "ft", "feet": "ft", "meter": "m", "metre": "m",
                "meters": "m", "metres": "m"}
_UNIT_WORDS = {"m": "metres", "cm": "centimetres", "mm": "millimetres", "in": "inches", "ft": "feet",
               "cmu": "CMU units (x0.056444)"}
#: subject heights (m) a unit may give: adults and children
PLAUSIBLE_HEIGHT_M = (1.0, 2.2)
_AXES = {"X": 0, "Y": 1, "Z": 2}

# what `detect_mapping` gives for the CMU (cgspeed) and Bandai Namco files: the maps this importer
# started with, so that these files import as before
CMU_MAP: dict[str, list[str]] = {
    "pelvis": ["LeftUpLeg", "RightUpLeg"], "l_hip": ["LeftUpLeg"], "r_hip": ["RightUpLeg"],
    "l_knee": ["LeftLeg"], "r_knee": ["RightLeg"], "l_ankle": ["LeftFoot"], "r_ankle": ["RightFoot"],
    "l_toe": ["LeftToeBase"], "r_toe": ["RightToeBase"], "spine": ["Spine"], "thorax": ["Neck"],
    "head": ["Head", "EndSite(Head)"], "head_top": ["EndSite(Head)"],
    "l_shoulder": ["LeftArm"], "r_shoulder": ["RightArm"], "l_elbow": ["LeftForeArm"],
    "r_elbow": ["RightForeArm"], "l_wrist": ["LeftHand"], "r_wrist": ["RightHand"],
}
BANDAI_MAP: dict[str, list[str]] = {
    "pelvis": ["UpperLeg_L", "UpperLeg_R"], "l_hip": ["UpperLeg_L"], "r_hip": ["UpperLeg_R"],
    "l_knee": ["LowerLeg_L"], "r_knee": ["LowerLeg_R"], "l_ankle": ["Foot_L"], "r_ankle": ["Foot_R"],
    "l_toe": ["Toes_L"], "r_toe": ["Toes_R"], "spine": ["Spine"], "thorax": ["Neck"], "head": ["Head"],
    "l_shoulder": ["UpperArm_L"], "r_shoulder": ["UpperArm_R"], "l_elbow": ["LowerArm_L"],
    "r_elbow": ["LowerArm_R"], "l_wrist": ["Hand_L"], "r_wrist": ["Hand_R"],
}

#: landmarks named per side (the tables give them without the side)
_SIDED = ("hip", "knee", "ankle", "toe", "shoulder", "elbow", "wrist")
#: naming family -> {landmark (sided ones without l_/r_): names it may have, first present wins}.
#: "EndSite(x)" is the end site below the joint that name x resolves to. See the module docstring.
NAME_TABLES: dict[str, dict[str, tuple[str, ...]]] = {
    "cmu": {  # MotionBuilder names: CMU's cgspeed conversion, SFU, Mixamo, Truebones
        "hip": ("UpLeg",), "knee": ("Leg",), "ankle": ("Foot",), "toe": ("ToeBase", "Toe", "Toes", "EndSite(Foot)"),
        "shoulder": ("Arm",), "elbow": ("ForeArm",), "wrist": ("Hand",),
        "spine": ("Spine",), "thorax": ("Neck",), "head": ("Head",),
        "head_top": ("HeadTop_End", "HeadTop", "Head_End", "HeadEnd", "EndSite(Head)"),
    },
    "bandai": {  # Bandai Namco's dataset; also Unity humanoid names (LeftUpperLeg, LeftLowerArm...)
        "hip": ("UpperLeg",), "knee": ("LowerLeg",), "ankle": ("Foot",), "toe": ("Toes", "EndSite(Foot)"),
        "shoulder": ("UpperArm",), "elbow": ("LowerArm",), "wrist": ("Hand",),
        "spine": ("Spine",), "thorax": ("Neck",), "head": ("Head",), "head_top": ("EndSite(Head)",),
    },
    "cmu_original": {  # Biovision-style names: CMU's own BVH files, Xsens MVN's BVH export
        "hip": ("Hip",), "knee": ("Knee",), "ankle": ("Ankle",), "toe": ("Toe", "ToeBase", "EndSite(Ankle)"),
        "shoulder": ("Shoulder",), "elbow": ("Elbow",), "wrist": ("Wrist",),
        "spine": ("Chest", "Spine"), "thorax": ("lowerneck", "Neck"), "head": ("Head",),
        "head_top": ("EndSite(Head)", "HeadTop_End", "Head_End"),
    },
    "biped": {  # 3ds Max Biped: "Bip01 L Thigh" ("Bip01 " is dropped when names are compared)
        "hip": ("Thigh",), "knee": ("Calf",), "ankle": ("Foot",), "toe": ("Toe0", "Toe", "EndSite(Foot)"),
        "shoulder": ("UpperArm",), "elbow": ("Forearm",), "wrist": ("Hand",),
        "spine": ("Spine",), "thorax": ("Neck",), "head": ("Head",), "head_top": ("HeadNub", "EndSite(Head)"),
    },
    "rokoko_xsens": {  # segment names: Xsens MVN (LeftUpperLeg, L3, T12), Rokoko (LeftThigh, LeftShin)
        "hip": ("UpperLeg", "Thigh", "UpLeg"), "knee": ("LowerLeg", "Shin", "Calf", "Leg"), "ankle": ("Foot",),
        "toe": ("Toe", "Toes", "ToeBase", "EndSite(Foot)"),
        "shoulder": ("UpperArm", "Arm"), "elbow": ("LowerArm", "ForeArm"), "wrist": ("Hand",),
        "spine": ("L3", "T12", "Spine", "Spine1", "Chest"), "thorax": ("Neck",), "head": ("Head",),
        "head_top": ("HeadTop_End", "Head_End", "HeadEnd", "EndSite(Head)"),
    },
}
#: landmarks a mapping must provide (the rest are optional or derived)
REQUIRED_LANDMARKS = ("pelvis", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe",
                      "thorax", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist")


@dataclasses.dataclass
class BvhMotion:
    """A parsed BVH file. Joints (end sites included, named "EndSite(<parent>)") in file order."""

    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3) file units
    channels: list[tuple[str, ...]]  # per joint, e.g. ("Xposition", ..., "Zrotation")
    frames: np.ndarray  # (T, C) channel values: file units and degrees
    fps: float
    path: str = "<bvh>"

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def channel_index(self) -> list[int]:
        """First column of each joint's channels in `frames`."""
        out, c = [], 0
        for ch in self.channels:
            out.append(c)
            c += len(ch)
        return out


def _err(path, problem, field=None):
    return InputError(path, problem, "pass a valid BVH file (HIERARCHY with ROOT/JOINT/End Site blocks, then MOTION).", field)


def parse_bvh(text: str, path: Path | str = "<bvh>") -> BvhMotion:
    tok = text.split()
    n = len(tok)
    i = 0

    def need(k=1):
        if i + k > n:
            raise _err(path, "ends in the middle of the HIERARCHY section (file truncated?).")

    def number(s, what):
        try:
            v = float(s)
        except ValueError:
            raise _err(path, f"expected a number for {what}, found {s!r}.", what) from None
        if not np.isfinite(v):
            raise _err(path, f"{what} is not finite ({s!r}).", what)
        return v

    if not tok or tok[0].upper() != "HIERARCHY":
        raise _err(path, "does not start with HIERARCHY (not a BVH file).")
    i = 1
    names, parents, offsets, channels = [], [], [], []
    stack: list[int] = []
    need()
    if tok[i].upper() != "ROOT":
        raise _err(path, f"expected ROOT after HIERARCHY, found {tok[i]!r}.")
    while True:
        need()
        t = tok[i]
        up = t.upper()
        if up in ("ROOT", "JOINT"):
            if up == "ROOT" and names:
                raise _err(path, "has more than one ROOT; only one skeleton per file is supported.")
            need(3)
            # names may hold spaces (3ds Max: "JOINT Bip01 L Thigh"): the name runs up to the "{"
            k = i + 2
            while k < min(n, i + 9) and tok[k] != "{":
                k += 1
            name = " ".join(tok[i + 1:k])
            if k >= n or tok[k] != "{":
                raise _err(path, f"expected '{{' after {t} {tok[i + 1]}.", tok[i + 1])
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append(None)
            channels.append(())
            stack.append(len(names) - 1)
            i = k + 1
        elif up == "END":
            need(3)
            if not stack:
                raise _err(path, "End Site outside a joint.")
            if tok[i + 2] != "{":
                raise _err(path, "expected '{' after End Site.")
            names.append(f"EndSite({names[stack[-1]]})")
            parents.append(stack[-1])
            offsets.append(None)
            channels.append(())
            stack.append(len(names) - 1)
            i += 3
        elif up == "OFFSET":
            need(4)
            if not stack:
                raise _err(path, "OFFSET outside a joint.")
            offsets[stack[-1]] = [number(tok[i + k], f"OFFSET of {names[stack[-1]]}") for k in (1, 2, 3)]
            i += 4
        elif up == "CHANNELS":
            need(2)
            if not stack:
                raise _err(path, "CHANNELS outside a joint.")
            j = stack[-1]
            try:
                k = int(tok[i + 1])
            except ValueError:
                raise _err(path, f"expected a channel count for {names[j]}, found {tok[i + 1]!r}.", names[j]) from None
            if k not in (0, 3, 6):
                raise _err(path, f"joint {names[j]} has {k} channels; 3 (rotations) or 6 (positions + rotations) are supported.", names[j])
            need(2 + k)
            ch = tuple(tok[i + 2:i + 2 + k])
            for c in ch:
                if len(c) != 9 or c[0].upper() not in _AXES or c[1:].lower() not in ("position", "rotation"):
                    raise _err(path, f"joint {names[j]} has an unknown channel {c!r}.", names[j])
            if sum(c[1:].lower() == "rotation" for c in ch) not in (0, 3):
                raise _err(path, f"joint {names[j]} needs 3 rotation channels.", names[j])
            channels[j] = ch
            i += 2 + k
        elif t == "}":
            if not stack:
                raise _err(path, "has an unmatched '}'.")
            j = stack.pop()
            if offsets[j] is None:
                raise _err(path, f"joint {names[j]} has no OFFSET.", names[j])
            i += 1
            if not stack:
                break
        else:
            raise _err(path, f"unexpected token {t!r} in HIERARCHY.")
    # MOTION
    if i + 6 > n or tok[i].upper() != "MOTION" or tok[i + 1].lower() != "frames:" \
            or tok[i + 3].lower() != "frame" or tok[i + 4].lower() != "time:":
        raise _err(path, "expected 'MOTION', 'Frames: N', 'Frame Time: DT' after the hierarchy (file truncated?).", "MOTION")
    try:
        T = int(tok[i + 2])
    except ValueError:
        raise _err(path, f"Frames must be an integer, found {tok[i + 2]!r}.", "Frames") from None
    dt = number(tok[i + 5], "Frame Time")
    if T < 1:
        raise _err(path, f"has {T} frames.", "Frames")
    if not 1e-4 <= dt <= 1.0:
        raise _err(path, f"Frame Time must be seconds per frame in 0.0001..1, found {dt}.", "Frame Time")
    C = sum(len(c) for c in channels)
    data = tok[i + 6:]
    if len(data) < T * C:
        raise _err(path, f"MOTION holds {len(data)} values, fewer than Frames x channels = {T} x {C} (file truncated?).", "MOTION")
    if len(data) > T * C:
        raise _err(path, f"MOTION holds {len(data)} values, more than Frames x channels = {T} x {C}.", "MOTION")
    try:
        frames = np.array(data, dtype=np.float64).reshape(T, C)
    except ValueError:
        raise _err(path, "MOTION contains a value that is not a number.", "MOTION") from None
    if not np.isfinite(frames).all():
        raise _err(path, "MOTION contains non-finite values.", "MOTION")
    return BvhMotion(names=names, parents=np.array(parents), offsets=np.array(offsets, np.float64),
                     channels=channels, frames=frames, fps=1.0 / dt, path=str(path))


def load_bvh(path: Path | str) -> BvhMotion:
    path = Path(path)
    if not path.exists():
        raise InputError(path, "file not found.", "check the path.")
    if not path.is_file():
        raise InputError(path, "is a folder, not a BVH file.", "pass the .bvh file.")
    try:
        text = path.read_text(encoding="utf-8-sig", errors="strict")  # -sig: exporters on Windows write a BOM
    except UnicodeDecodeError:
        raise _err(path, "is not a text file.") from None
    return parse_bvh(text, path)


def _axis_rot(axis: int, deg: np.ndarray) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def forward_kinematics(motion: BvhMotion) -> np.ndarray:
    """(T, J, 3) world joint positions in file units and file axes (Y up)."""
    T = motion.n_frames
    J = len(motion.names)
    pos = np.zeros((T, J, 3))
    rot = np.zeros((T, J, 3, 3))
    starts = motion.channel_index()
    for j in range(J):
        t_local = np.broadcast_to(motion.offsets[j], (T, 3)).copy()
        R_local = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        has_pos = False
        for k, c in enumerate(motion.channels[j]):
            v = motion.frames[:, starts[j] + k]
            ax = _AXES[c[0].upper()]
            if c[1:].lower() == "position":
                if not has_pos:
                    t_local[:] = 0.0
                    has_pos = True
                t_local[:, ax] = v
            else:
                R_local = R_local @ _axis_rot(ax, v)
        p = motion.parents[j]
        if p < 0:
            pos[:, j], rot[:, j] = t_local, R_local
        else:
            pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], t_local)
            rot[:, j] = rot[:, p] @ R_local
    return pos


def rest_positions(motion: BvhMotion) -> np.ndarray:
    """(J, 3) joint positions of the rest pose (OFFSETs only), file units and axes."""
    pos = np.zeros((len(motion.names), 3))
    for j, p in enumerate(motion.parents):
        pos[j] = motion.offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos


def _parse_unit(motion: BvhMotion, unit) -> float:
    if isinstance(unit, str) and UNIT_ALIASES.get(unit.strip().lower(), unit.strip().lower()) in UNITS_M:
        return UNITS_M[UNIT_ALIASES.get(unit.strip().lower(), unit.strip().lower())]
    try:
        s = float(unit)
    except (TypeError, ValueError):
        raise InputError(motion.path, f"unknown unit {unit!r}.", f"use one of {list(UNITS_M)} or metres per unit as a number.", "unit") from None
    if not (np.isfinite(s) and s > 0):
        raise InputError(motion.path, f"unit scale must be positive, found {unit!r}.", "pass metres per unit, e.g. 0.01.", "unit")
    return s


def standing_height_units(motion: BvhMotion, mapping: dict[str, list[str]] | None = None,
                          positions: np.ndarray | None = None) -> float:
    """The subject's standing height in file units (module docstring, "Units"); NaN if unknown."""
    pos = forward_kinematics(motion) if positions is None else positions
    with np.errstate(all="ignore"):
        if mapping is None:
            y = pos[..., 1]
            return float(np.percentile(y.max(1) - y.min(1), 95))
        idx = {n: k for k, n in enumerate(motion.names)}

        def lm(name):
            src = mapping.get(name)
            return pos[:, [idx[s] for s in src]].mean(1) if src else None

        top = next(p for p in (lm("head_top"), lm("head"), lm("thorax")) if p is not None)
        feet = [p for p in (lm(f"{s}_{j}") for s in "lr" for j in ("ankle", "toe", "heel")) if p is not None]
        lowest = np.min(np.stack([f[:, 1] for f in feet]), 0)
        upright = float(np.percentile(top[:, 1] - lowest, 95))

        def seg(a, b):
            return np.linalg.norm(a - b, axis=-1)

        legs = [seg(lm(f"{s}_hip"), lm(f"{s}_knee")) + seg(lm(f"{s}_knee"), lm(f"{s}_ankle")) for s in "lr"]
        chain = seg(top, lm("thorax")) + seg(lm("thorax"), lm("pelvis")) + 0.5 * (legs[0] + legs[1])
        return max(upright, float(np.median(chain)))


def _plausibility(height_m: float) -> float:
    """|u|: 0 in the middle of PLAUSIBLE_HEIGHT_M (log scale), 1 at its edges."""
    lo, hi = PLAUSIBLE_HEIGHT_M
    mid = np.sqrt(lo * hi)
    return abs(float(np.log(height_m / mid) / np.log(hi / mid)))


def infer_unit(motion: BvhMotion, mapping: dict[str, list[str]] | None = None,
               positions: np.ndarray | None = None) -> tuple[str, float, float]:
    """(unit name, metres per unit, the subject's height in metres) from the subject's standing
    height (module docstring, "Units"). Raises InputError when no unit, or two, fit."""
    H = standing_height_units(motion, mapping, positions)
    if not (np.isfinite(H) and H > 0):
        raise InputError(motion.path, "cannot tell the length unit: the skeleton has no height.",
                         "pass --unit m, cm, mm, in, ft, cmu, or metres per unit as a number.", "unit")
    lo, hi = PLAUSIBLE_HEIGHT_M
    ranked = sorted(((_plausibility(H * s), name, s) for name, s in UNITS_M.items()))
    readings = ", ".join(f"{n} {H * s:.2f} m" for _, n, s in sorted(ranked, key=lambda r: r[2]))
    (u1, n1, s1), (u2, n2, s2) = ranked[0], ranked[1]
    if u1 > 1.25:
        raise InputError(motion.path, f"cannot tell the length unit: the subject is {H:.4g} units tall, which "
                         f"is no plausible height ({lo:g}-{hi:g} m) in any unit ({readings}).",
                         "pass --unit m, cm, mm, in, ft, cmu, or metres per unit as a number "
                         "(Python: unit=...).", "unit")
    if u2 <= 1.25 and u2 - u1 < 0.3:
        raise InputError(motion.path, f"cannot tell the length unit: the subject is {H:.4g} units tall, "
                         f"{H * s1:.2f} m in {_UNIT_WORDS[n1]} or {H * s2:.2f} m in {_UNIT_WORDS[n2]}, both about "
                         "as plausible.",
                         f"pass --unit {n1} or --unit {n2} (Python: unit='{n1}').", "unit")
    return n1, s1, H * s1


def unit_scale(motion: BvhMotion, unit: str | float | None = None, mapping: dict[str, list[str]] | None = None,
               positions: np.ndarray | None = None) -> float:
    """Metres per file unit: `unit` if given, else `infer_unit` (see module docstring)."""
    if unit is not None:
        return _parse_unit(motion, unit)
    return infer_unit(motion, mapping, positions)[1]


def y_up_to_z_up(p: np.ndarray) -> np.ndarray:
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


_SEPARATORS = re.compile(r"[\s_\-.]+")
_SIDE_WORDS = {"l": "l", "left": "l", "r": "r", "right": "r"}


def name_key(name: str, drop_prefix: str = "") -> tuple[str, str]:
    """(side 'l'/'r'/'', name) of a joint name as the tables compare it (module docstring)."""
    n = re.split(r"[:|]", name)[-1]
    if drop_prefix and n.startswith(drop_prefix):
        n = n[len(drop_prefix):]
    n = re.sub(r"^bip0*\d+(?=[\s_\-.]|$)", "", n, flags=re.IGNORECASE)
    tokens = [t for t in _SEPARATORS.split(n) if t]
    side = ""
    if len(tokens) > 1 and tokens[0].lower() in _SIDE_WORDS:
        side, tokens = _SIDE_WORDS[tokens[0].lower()], tokens[1:]
    elif len(tokens) > 1 and tokens[-1].lower() in _SIDE_WORDS:
        side, tokens = _SIDE_WORDS[tokens[-1].lower()], tokens[:-1]
    else:
        t = "".join(tokens)
        # "LThigh" but not "LowerBack": a lone L/R counts only before a capitalised word
        m = (re.fullmatch(r"(left|right)(.+)", t, re.IGNORECASE) or re.fullmatch(r"([LR])([A-Z][a-z].*)", t)
             or re.fullmatch(r"(.+?)(left|right)", t, re.IGNORECASE))
        if m:
            a, b = m.groups()
            side_word, rest = (a, b) if a.lower() in _SIDE_WORDS else (b, a)
            side, tokens = _SIDE_WORDS[side_word.lower()], [rest]
    return side, "".join(tokens).lower()


def _loose_key(name: str) -> str:
    return _SEPARATORS.sub("", re.split(r"[:|]", name)[-1]).lower()


def _common_prefix(names: list[str]) -> str:
    p = names[0] if names else ""
    for n in names[1:]:
        while not n.startswith(p):
            p = p[:-1]
    return p


def _resolve_table(motion: BvhMotion, table: dict[str, tuple[str, ...]], drop_prefix: str = "") -> dict[str, list[str]]:
    """The landmarks of `table` this file names: {landmark: [file joint names]} (maybe incomplete)."""
    index: dict[tuple[str, str], str] = {}
    for n in motion.names:
        if not n.startswith("EndSite("):
            index.setdefault(name_key(n, drop_prefix), n)
    present = set(motion.names)

    def find(spec: str, side: str):
        if spec.startswith("EndSite(") and spec.endswith(")"):
            j = find(spec[len("EndSite("):-1], side)
            return f"EndSite({j})" if j is not None and f"EndSite({j})" in present else None
        return index.get((side, name_key(spec)[1]))

    def first(landmark: str, side: str = ""):
        for spec in table.get(landmark, ()):
            j = find(spec, side)
            if j is not None:
                return j
        return None

    out: dict[str, list[str]] = {}
    for lm in ("spine", "thorax", "head", "head_top"):
        j = first(lm)
        if j is not None:
            out[lm] = [j]
    for lm in _SIDED:
        for s in "lr":
            j = first(lm, s)
            if j is not None:
                out[f"{s}_{lm}"] = [j]
    if "l_hip" in out and "r_hip" in out:
        out["pelvis"] = out["l_hip"] + out["r_hip"]
    if "head_top" in out and "head" in out:
        rest = rest_positions(motion)
        k = {n: i for i, n in enumerate(motion.names)}
        gap = np.linalg.norm(rest[k[out["head_top"][0]]] - rest[k[out["head"][0]]])
        reach = np.linalg.norm(rest[k[out["head"][0]]] - rest[k[out["l_hip"][0]]]) if "l_hip" in out else 0.0
        if gap <= 0.02 * reach:  # a zero-length end site (Bandai) is no head top
            del out["head_top"]
        else:
            out["head"] = out["head"] + out["head_top"]
    return out


def detect_skeleton(motion: BvhMotion) -> tuple[str, dict[str, list[str]]]:
    """(naming family, {landmark: [file joint names]}) from `NAME_TABLES` (module docstring)."""
    joints = [n for n in motion.names if not n.startswith("EndSite(")]
    prefix = _common_prefix([re.split(r"[:|]", n)[-1] for n in joints])
    attempts = [""] + ([prefix] if len(prefix) >= 2 else [])
    best, best_missing = None, None
    for drop in attempts:
        for family, table in NAME_TABLES.items():
            m = _resolve_table(motion, table, drop)
            missing = [lm for lm in REQUIRED_LANDMARKS if lm not in m]
            if not missing:
                return family, m
            if best_missing is None or len(missing) < len(best_missing):
                best, best_missing = family, missing
    raise InputError(motion.path, f"unknown skeleton: no joints found for landmarks {sorted(best_missing)} "
                     f"(closest naming: {best}); the file's joints are {joints}.",
                     "pass a mapping, e.g. --bvh-map pelvis=LHip+RHip,l_hip=LHip,... (CLI) or "
                     "mapping={'pelvis': ['LHip', 'RHip'], ...} (Python), naming a joint for each of "
                     + ", ".join(REQUIRED_LANDMARKS) + ".", "joints")


def detect_mapping(motion: BvhMotion) -> dict[str, list[str]]:
    """{landmark: [file joint names]} for a skeleton of a known naming (`detect_skeleton`)."""
    return detect_skeleton(motion)[1]


def _match_user_names(motion: BvhMotion, mapping: dict[str, list[str]]) -> dict[str, list[str]]:
    """A user's mapping with each name not in the file replaced by the one file joint that equals
    it up to prefix, case and separators (names stay as given when none or several do)."""
    present = set(motion.names)
    loose: dict[str, list[str]] = {}
    for n in motion.names:
        loose.setdefault(_loose_key(n), []).append(n)

    def fix(name: str) -> str:
        if name in present:
            return name
        if name.startswith("EndSite(") and name.endswith(")"):
            inner = fix(name[len("EndSite("):-1])
            return f"EndSite({inner})" if f"EndSite({inner})" in present else name
        hits = loose.get(_loose_key(name), [])
        return hits[0] if len(hits) == 1 else name

    return {lm: [fix(s) for s in src] for lm, src in mapping.items()}


def _derive_heel(ankle, toe, knee):
    rest = skeleton.rest_landmarks_default()
    i = skeleton.LANDMARKS.index

    def basis(a, t, k):
        d = t - a
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        s = a - k
        nrm = s - np.sum(s * d, -1, keepdims=True) * d
        return d, nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)

    d0, n0 = basis(rest[i("l_ankle")], rest[i("l_toe")], rest[i("l_knee")])
    off = rest[i("l_heel")] - rest[i("l_ankle")]
    a_, b_ = float(off @ d0), float(off @ n0)
    d, nrm = basis(ankle, toe, knee)
    return ankle + a_ * d + b_ * nrm


def bvh_landmarks_world(motion: BvhMotion, unit: str | float | None = None,
                        mapping: dict[str, list[str]] | None = None) -> tuple[np.ndarray, float]:
    """Our 22 landmarks from a BVH motion: ((T, 22, 3) world z-up metres, NaN where unmapped; fps)."""
    m = _match_user_names(motion, mapping) if mapping is not None else detect_mapping(motion)
    idx = {n: k for k, n in enumerate(motion.names)}
    bad = sorted({s for src in m.values() for s in src if s not in idx})
    unknown_lm = sorted(set(m) - set(skeleton.LANDMARKS))
    missing = [lm for lm in REQUIRED_LANDMARKS if not m.get(lm)]
    if bad or unknown_lm or missing:
        raise InputError(motion.path, "the joint mapping does not fit this file: "
                         + "; ".join(x for x in (f"joints not in the file {bad}" if bad else "",
                                                 f"unknown landmarks {unknown_lm}" if unknown_lm else "",
                                                 f"landmarks without a joint {missing}" if missing else "") if x)
                         + f". File joints: {[n for n in motion.names if not n.startswith('EndSite(')]}.",
                         f"map each of {list(REQUIRED_LANDMARKS)} to joints of the file; landmarks are {list(skeleton.LANDMARKS)}.",
                         "mapping")
    fk = forward_kinematics(motion)
    scale = unit_scale(motion, unit, m, fk)
    pos = y_up_to_z_up(fk) * scale
    T = motion.n_frames
    out = np.full((T, skeleton.N_LANDMARKS, 3), np.nan)
    for li, lm in enumerate(skeleton.LANDMARKS):
        src = m.get(lm)
        if src:
            out[:, li] = pos[:, [idx[s] for s in src]].mean(1)
    L = skeleton.LANDMARKS.index
    for s in "lr":
        if not m.get(f"{s}_heel"):
            out[:, L(f"{s}_heel")] = _derive_heel(out[:, L(f"{s}_ankle")], out[:, L(f"{s}_toe")], out[:, L(f"{s}_knee")])
    return out, motion.fps


def parse_mapping(spec: str, path: Path | str = "--bvh-map") -> dict[str, list[str]]:
    """'pelvis=LHip+RHip,l_hip=LHip' -> {'pelvis': ['LHip', 'RHip'], 'l_hip': ['LHip']}."""
    out = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        if "=" not in part:
            raise InputError(path, f"mapping entry {part!r} has no '='.", "write landmark=Joint or landmark=JointA+JointB.", "mapping")
        k, v = part.split("=", 1)
        out[k.strip()] = [s.strip() for s in v.split("+") if s.strip()]
    return out


def _camera_pose(landmarks_world: np.ndarray, distance_m: float, height_m: float, min_depth_m: float = 2.0):
    L = skeleton.LANDMARKS.index
    flat = landmarks_world.reshape(-1, 3)
    target = np.nanmean(flat, 0)
    left = np.nanmean(landmarks_world[:, L("l_hip")] - landmarks_world[:, L("r_hip")], 0)
    fwd = np.cross(left, [0.0, 0.0, 1.0])
    fwd[2] = 0.0
    fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-9 else np.array([1.0, 0.0, 0.0])
    side = np.cross([0.0, 0.0, 1.0], fwd)
    candidates = [fwd, side, -side, -fwd]

    def pose(direction, dist):
        c = np.array([target[0], target[1], height_m]) + dist * direction
        z = target - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], 1)
        T[:3, 3] = c
        return T

    def min_depth(T):
        cam = camera.transform_points(camera.invert_transform(T), flat)
        return float(np.nanmin(cam[:, 2]))

    for d in candidates:
        T = pose(d, distance_m)
        if min_depth(T) >= min_depth_m:
            return T
    d = max(candidates, key=lambda d: min_depth(pose(d, distance_m)))
    dist = distance_m
    while min_depth(pose(d, dist)) < min_depth_m:
        dist += 0.5
    return pose(d, dist)


def mocap_to_estimates(landmarks_world: np.ndarray, fps: float, distance_m: float = 4.5, height_m: float = 1.3,
                       image_size: tuple[int, int] = (1280, 720), focal_px: float = 1000.0,
                       ) -> tuple[KinematicEstimates, np.ndarray]:
    """Clean mocap seen by a virtual static camera -> (KinematicEstimates 'diffphy22', world_from_camera (4, 4)).

    landmarks_world (T, 22, 3) z-up metres. The camera stands `distance_m` from the motion's mean
    position, `height_m` above the ground, looking at that mean position: in front of the subject
    (mean facing direction from the hips) unless the motion would come closer than 2 m to it (a walk
    towards the camera), then from the side, then behind, and failing all, further away.
    3D is in the camera frame; 2D is its projection; confidence 1 (0 for NaN landmarks).
    """
    lw = np.asarray(landmarks_world, np.float64)
    if lw.ndim != 3 or lw.shape[1:] != (skeleton.N_LANDMARKS, 3):
        raise ValueError(f"landmarks_world must be (T, {skeleton.N_LANDMARKS}, 3), got {lw.shape}")
    world_from_camera = _camera_pose(lw, distance_m, height_m)
    cam = camera.transform_points(camera.invert_transform(world_from_camera), lw)
    w, h = image_size
    K = np.array([focal_px, focal_px, w / 2.0, h / 2.0])
    uv = camera.project(cam, K)
    conf = np.where(np.isfinite(cam).all(-1), 1.0, 0.0)
    uv = np.where(conf[..., None] > 0, uv, np.nan)
    est = KinematicEstimates(fps=float(fps), image_size=(int(w), int(h)), intrinsics=K, convention="diffphy22",
                             keypoints_2d=uv, confidence_2d=conf, joints_3d=cam)
    return est, world_from_camera


def load_bvh_estimates(path: Path | str, unit: str | float | None = None, mapping: dict[str, list[str]] | None = None,
                       **camera_kw) -> KinematicEstimates:
    """Importer `bvh`: a BVH file -> clean-mocap estimates seen by the virtual camera."""
    motion = load_bvh(path)
    lm, fps = bvh_landmarks_world(motion, unit, mapping)
    est, _ = mocap_to_estimates(lm, fps, **camera_kw)
    return est
