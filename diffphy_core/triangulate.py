"""Multi-view pseudo ground truth: Qualisys calibration (.qca.txt) + confidence-weighted DLT.

Calibration convention (../shared/data/README.md, checked there by triangulation): with R the
file's rotation matrix (r11..r33) and C its position (x, y, z in mm), the world-to-camera rotation
is diag(1, -1, -1) @ R, the translation -(diag(1, -1, -1) @ R) @ C / 1000 (metres), and the
intrinsics are the sensor-unit values divided by 64: K = [[fU, 0, cU], [0, fV, cV], [0, 0, 1]] / 64.
World z is up, metres. Lens distortion is read but not applied (its convention is Qualisys' own;
without it the four Pose2Sim views agree to a median of ~16 px).
"""
from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .errors import InputError

#: Qualisys stores intrinsics in sub-pixel sensor units: 64 per pixel
QUALISYS_SUBPIXELS = 64.0
_FLIP = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass
class CalibratedCamera:
    """One calibrated camera: K (3, 3) px, world->camera rotation R (3, 3), translation t (3,) m."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]  # width, height px
    distortion: np.ndarray  # (5,) k1, k2, k3, p1, p2 as stored (not applied)

    @property
    def projection(self) -> np.ndarray:
        """(3, 4) P = K [R | t]."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def camera_from_world(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def intrinsics(self) -> np.ndarray:
        """(4,) fx, fy, cx, cy px (KinematicEstimates' layout)."""
        return np.array([self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]])

    @property
    def center_m(self) -> np.ndarray:
        return -self.R.T @ self.t


def load_qca(path: Path | str) -> dict[str, CalibratedCamera]:
    """Parse a Qualisys calibration file: {serial: CalibratedCamera}, in file order."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "calibration file not found.", "check the path (a Qualisys .qca.txt file).")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(path, f"is not valid XML ({e}).", "pass the Qualisys calibration export (.qca.txt).") from None
    cams = {}
    for i, c in enumerate(root.iter("camera")):
        name = c.get("serial") or f"cam{i + 1:02d}"
        tr, it, fov = c.find("transform"), c.find("intrinsic"), c.find("fov_video")
        if tr is None or it is None:
            raise InputError(path, f"camera {name} has no <transform> or <intrinsic> element.",
                             "export the calibration with intrinsics from QTM.", name)
        try:
            R = np.array([[float(tr.get(f"r{a}{b}")) for b in "123"] for a in "123"])
            C = np.array([float(tr.get(k)) for k in "xyz"]) / 1000.0
            fu, fv = float(it.get("focalLengthU")), float(it.get("focalLengthV"))
            cu, cv = float(it.get("centerPointU")), float(it.get("centerPointV"))
            dist = np.array([float(it.get(k, 0.0)) for k in ("radialDistortion1", "radialDistortion2",
                                                             "radialDistortion3", "tangentalDistortion1",
                                                             "tangentalDistortion2")])
        except (TypeError, ValueError):
            raise InputError(path, f"camera {name} has a missing or non-numeric calibration attribute.",
                             "check r11..r33, x, y, z, focalLengthU/V and centerPointU/V.", name) from None
        if abs(np.linalg.det(R) - 1.0) > 1e-3:
            raise InputError(path, f"camera {name}'s rotation matrix is not a rotation (det {np.linalg.det(R):.4f}).",
                             "check r11..r33.", name)
        if fov is not None:
            size = (int(fov.get("right")) - int(fov.get("left")) + 1, int(fov.get("bottom")) - int(fov.get("top")) + 1)
        else:
            size = (int(round(2 * cu / QUALISYS_SUBPIXELS)), int(round(2 * cv / QUALISYS_SUBPIXELS)))
        Rw = _FLIP @ R
        K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, QUALISYS_SUBPIXELS]]) / QUALISYS_SUBPIXELS
        cams[name] = CalibratedCamera(name=name, K=K, R=Rw, t=-Rw @ C, image_size=size, distortion=dist)
    if not cams:
        raise InputError(path, "contains no <camera> element.", "pass a Qualisys calibration export (.qca.txt).")
    return cams


def project(P: np.ndarray, points_w: np.ndarray) -> np.ndarray:
    """(..., 3) world points (m) through a (3, 4) projection -> (..., 2) px."""
    h = points_w @ P[:, :3].T + P[:, 3]
    return h[..., :2] / h[..., 2:3]


def triangulate_points(uv_px: np.ndarray, conf: np.ndarray, projections: np.ndarray | list[np.ndarray],
                       min_conf: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Confidence-weighted linear (DLT) triangulation.

    uv_px (V, N, 2) pixels, conf (V, N) in [0, 1], projections (V, 3, 4). A view enters a point's
    system when its confidence is >= min_conf and its pixel is finite; its two rows
    (u P3 − P1, v P3 − P2) are scaled by the confidence, so a doubtful view pulls less.
    Returns points (N, 3) world m (NaN with fewer than 2 views) and views used (N,) int.
    """
    uv = np.asarray(uv_px, np.float64)
    P = np.asarray(projections, np.float64)
    w = np.nan_to_num(np.asarray(conf, np.float64))
    use = np.isfinite(uv).all(-1) & (w >= min_conf)
    w = np.where(use, w, 0.0)
    uv0 = np.nan_to_num(uv)
    rows_u = uv0[..., 0:1] * P[:, None, 2] - P[:, None, 0]  # (V, N, 4)
    rows_v = uv0[..., 1:2] * P[:, None, 2] - P[:, None, 1]
    # rows scaled to unit norm first so that far and near views weigh by confidence only
    rows = np.stack([rows_u, rows_v], 1)  # (V, 2, N, 4)
    rows = rows / np.maximum(np.linalg.norm(rows, axis=-1, keepdims=True), 1e-12)
    rows = rows * w[:, None, :, None]
    A = np.transpose(rows, (2, 0, 1, 3)).reshape(uv.shape[1], -1, 4)  # (N, 2V, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1]
    n = use.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        pts = X[:, :3] / X[:, 3:4]
    pts[n < 2] = np.nan
    return pts, n


def triangulate(uv_px: np.ndarray, conf: np.ndarray, cameras: list[CalibratedCamera], min_conf: float = 0.3,
                reject_px: float | None = 40.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate (V, T, K, 2) keypoints of V calibrated views.

    With reject_px, a point seen by 3+ views whose worst view reprojects more than reject_px away
    is triangulated again without that view (the Pose2Sim clip has a second person in the
    background of some views, whom a detector sometimes picks up).
    Returns points (T, K, 3) world m, views used (T, K), reprojection error (V, T, K) px (NaN for
    views not used).
    """
    uv = np.asarray(uv_px, np.float64)
    c = np.nan_to_num(np.asarray(conf, np.float64))
    V, T, Kk = uv.shape[:3]
    P = np.stack([cam.projection for cam in cameras])
    uvf, cf = uv.reshape(V, -1, 2), c.reshape(V, -1)
    pts, n = triangulate_points(uvf, cf, P, min_conf)
    err = _reproj(pts, uvf, cf >= min_conf, P)
    if reject_px is not None:
        worst = np.nanargmax(np.where(np.isfinite(err), err, -1.0), axis=0)
        redo = (n >= 3) & (np.nanmax(np.where(np.isfinite(err), err, -1.0), axis=0) > reject_px)
        if redo.any():
            c2 = cf.copy()
            c2[worst[redo], np.flatnonzero(redo)] = 0.0
            p2, n2 = triangulate_points(uvf[:, redo], c2[:, redo], P, min_conf)
            pts[redo], n[redo] = p2, n2
            cf = c2
            err = _reproj(pts, uvf, cf >= min_conf, P)
    return pts.reshape(T, Kk, 3), n.reshape(T, Kk), err.reshape(V, T, Kk)


def _reproj(pts, uv, used, P):
    err = np.stack([np.linalg.norm(project(P[v], pts) - uv[v], axis=-1) for v in range(P.shape[0])])
    return np.where(used & np.isfinite(err), err, np.nan)


def to_camera(points_w: np.ndarray, cam: CalibratedCamera) -> np.ndarray:
    """(..., 3) world points (m) -> that camera's OpenCV frame (m)."""
    return points_w @ cam.R.T + cam.t
