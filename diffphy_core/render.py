"""A small OpenCV renderer for the capsule body: checkered ground in perspective, soft ground
shadows, and shaded capsules painted back to front. Frames are RGB uint8 (H, W, 3).

Used to film the synthetic demo; it is a painter's-algorithm sketch, not a rasteriser (capsules
are sorted by mean depth, so two crossing capsules may overlap in the wrong order for a frame).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from . import body as body_mod
from . import camera, skeleton

_SKY_TOP = np.array([200, 214, 230], np.float64)  # RGB
_SKY_HORIZON = np.array([236, 238, 240], np.float64)
_TILE_LIGHT = (206, 200, 188)
_TILE_DARK = (150, 146, 138)
_NEAR_M = 0.05  # near plane, metres in front of the camera
_SUBPIX = 4  # OpenCV fixed-point bits for sub-pixel polygon vertices
#: shading layers of a capsule: (radius fraction, brightness, offset towards the light in radii)
_LAYERS = ((1.0, 0.55, 0.0), (0.86, 0.78, 0.06), (0.62, 0.95, 0.16), (0.32, 1.12, 0.3))
_LIGHT_DIR_IMG = np.array([-0.45, -0.89])  # light from the upper left of the image


def _cv2():
    import cv2

    return cv2


def _clip_near(poly_cam: np.ndarray) -> np.ndarray:
    """Clip a convex camera-frame polygon (N, 3) against the plane z = _NEAR_M (Sutherland-Hodgman)."""
    out = []
    n = len(poly_cam)
    for i in range(n):
        a, b = poly_cam[i], poly_cam[(i + 1) % n]
        ina, inb = a[2] >= _NEAR_M, b[2] >= _NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            s = (_NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def _fill(img, pts_px: np.ndarray, color) -> None:
    cv2 = _cv2()
    p = np.round(np.asarray(pts_px) * (1 << _SUBPIX)).astype(np.int32)
    cv2.fillConvexPoly(img, p, color, lineType=cv2.LINE_AA, shift=_SUBPIX)


def background(camera_from_world: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int],
               tile_m: float = 0.5, extent_m: float = 8.0) -> np.ndarray:
    """Sky gradient + checkered ground plane z = 0 seen by a static camera. (H, W, 3) RGB uint8."""
    w, h = image_size
    fy, cy = intrinsics[1], intrinsics[3]
    # horizon row: where the camera's forward direction, flattened, projects
    R = camera_from_world[:3, :3]
    rows = np.arange(h)[:, None]
    fwd_w = R.T @ np.array([0.0, 0.0, 1.0])
    flat = np.array([fwd_w[0], fwd_w[1], 0.0])
    flat_c = R @ (flat / max(np.linalg.norm(flat), 1e-9))
    horizon = cy + fy * flat_c[1] / max(flat_c[2], 1e-9)
    s = np.clip(rows / max(horizon, 1.0), 0.0, 1.0)
    sky = (1 - s)[..., None] * _SKY_TOP + s[..., None] * _SKY_HORIZON
    img = np.ascontiguousarray(np.broadcast_to(sky, (h, w, 3)).astype(np.uint8))
    n = int(np.ceil(extent_m / tile_m))
    # far tiles first so near ones paint over them at the horizon
    tiles = [(i, j) for i in range(-n, n) for j in range(-n, n)]
    centres = np.array([[(i + 0.5) * tile_m, (j + 0.5) * tile_m, 0.0] for i, j in tiles])
    depth = camera.transform_points(camera_from_world, centres)[:, 2]
    for k in np.argsort(-depth):
        i, j = tiles[k]
        x0, y0 = i * tile_m, j * tile_m
        corners = np.array([[x0, y0, 0], [x0 + tile_m, y0, 0], [x0 + tile_m, y0 + tile_m, 0], [x0, y0 + tile_m, 0]])
        poly = _clip_near(camera.transform_points(camera_from_world, corners))
        if len(poly) < 3:
            continue
        base = np.array(_TILE_LIGHT if (i + j) % 2 == 0 else _TILE_DARK, np.float64)
        # fade distant tiles into the haze so the horizon is soft
        haze = np.clip((np.linalg.norm(centres[k]) - 3.0) / (extent_m - 3.0), 0.0, 0.85)
        col = (1 - haze) * base + haze * _SKY_HORIZON
        _fill(img, camera.project(poly, intrinsics), tuple(float(c) for c in col))
    return img


_RING = np.stack([np.cos(np.linspace(0, 2 * np.pi, 14, endpoint=False)),
                  np.sin(np.linspace(0, 2 * np.pi, 14, endpoint=False))], -1)


def _project(points_cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole projection of (..., 3) camera-frame points in front of the near plane, numpy only
    (camera.project also serves JAX and is slower per call)."""
    z = points_cam[..., 2:3]
    return points_cam[..., :2] / z * intrinsics[:2] + intrinsics[2:]


def _stadium(c0, c1, r0, r1) -> np.ndarray:
    """Convex outline (M, 2) of two discs (centres px, radii px): a projected capsule."""
    pts = np.concatenate([c0 + max(r0, 0.5) * _RING, c1 + max(r1, 0.5) * _RING])
    cv2 = _cv2()
    return cv2.convexHull(pts.astype(np.float32))[:, 0, :].astype(np.float64)


def capsule_colors(shape: body_mod.BodyShape) -> np.ndarray:
    """(G, 3) RGB per capsule: trunk and head warm, left limbs blue-ish, right limbs orange-ish,
    so a viewer can tell the sides apart (and spot a left/right swap in estimates)."""
    from .skeleton import BODIES

    cols = []
    for b in shape.capsule_body:
        name = BODIES[b]
        if name.startswith("l_"):
            cols.append((92, 132, 196))
        elif name.startswith("r_"):
            cols.append((214, 128, 74))
        elif name == "neck":
            cols.append((224, 186, 150))
        else:
            cols.append((196, 160, 120))
    return np.array(cols, np.float64)


def render_frame(bg: np.ndarray, shape: body_mod.BodyShape, body_pos: np.ndarray, body_quat: np.ndarray, camera_from_world: np.ndarray,
                 intrinsics: np.ndarray, colors: np.ndarray | None = None) -> np.ndarray:
    """Draw one pose (body_pos (17, 3) m, body_quat (17, 4) world) over a background image."""
    cv2 = _cv2()
    colors = capsule_colors(shape) if colors is None else colors
    img = bg.copy()
    ends_w = body_mod.capsule_endpoints_world(shape, np.asarray(body_pos), np.asarray(body_quat))  # (G, 2, 3)
    radius = shape.capsule_radius_m
    f = float(intrinsics[0])
    # contact shadows: capsules flattened straight down onto the ground, darker when close to it
    h_img, w_img = img.shape[:2]
    heights = np.maximum(ends_w[..., 2].min(-1) - radius, 0.0)
    flat = ends_w.copy()
    flat[..., 2] = 0.0
    flat_c = camera.transform_points(camera_from_world, flat)
    shapes = []
    for g in np.argsort(-heights):  # high (faint) shadows first, low (dark) ones painted over them
        if np.any(flat_c[g, :, 2] < _NEAR_M):
            continue
        px = _project(flat_c[g], intrinsics)
        r = f * radius[g] * (1.0 + heights[g]) / flat_c[g, :, 2]
        shapes.append((_stadium(px[0], px[1], r[0], r[1]), float(np.clip(0.45 - 0.35 * heights[g], 0.08, 0.45))))
    if shapes:
        # blur and blend only the shadow's bounding box: a full-frame float pass per frame is slow
        allp = np.concatenate([p for p, _ in shapes])
        pad = 12
        x0, y0 = np.clip(np.floor(allp.min(0)).astype(int) - pad, 0, [w_img, h_img])
        x1, y1 = np.clip(np.ceil(allp.max(0)).astype(int) + pad, 0, [w_img, h_img])
        if x1 > x0 and y1 > y0:
            shadow = np.zeros((y1 - y0, x1 - x0), np.float32)
            for p, strength in shapes:
                _fill(shadow, p - [x0, y0], strength)
            shadow = cv2.GaussianBlur(shadow, (0, 0), 3.0)
            roi = img[y0:y1, x0:x1]
            img[y0:y1, x0:x1] = (roi * (1.0 - shadow[..., None])).astype(np.uint8)
    ends_c = camera.transform_points(camera_from_world, ends_w)
    order = np.argsort(-ends_c[..., 2].mean(-1))  # far to near
    for g in order:
        if np.any(ends_c[g, :, 2] < _NEAR_M):
            continue
        px = _project(ends_c[g], intrinsics)
        r = f * radius[g] / ends_c[g, :, 2]
        for frac, bright, off in _LAYERS:
            shift = _LIGHT_DIR_IMG * off * r.mean()
            col = np.clip(colors[g] * bright, 0, 255)
            _fill(img, _stadium(px[0] + shift, px[1] + shift, r[0] * frac, r[1] * frac), tuple(float(c) for c in col))
    return img


def render_frames(shape: body_mod.BodyShape, qpos: np.ndarray, world_from_camera: np.ndarray,
                  intrinsics: np.ndarray, image_size: tuple[int, int]) -> Iterator[np.ndarray]:
    """Yield one RGB frame per pose of qpos (T, 71) (world frame), filmed by a static camera."""
    cam_from_world = camera.invert_transform(np.asarray(world_from_camera, np.float64))
    bg = background(cam_from_world, intrinsics, image_size)
    colors = capsule_colors(shape)
    q = np.asarray(qpos, np.float64)
    bp, bq, _ = body_mod.forward_kinematics(shape, *skeleton.split_qpos(q))
    for t in range(len(q)):
        yield render_frame(bg, shape, bp[t], bq[t], cam_from_world, intrinsics, colors)


def write_video(path: Path | str, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB frames to an mp4; uses diffphy_core.video when that module is present."""
    try:
        from .video import write_video as _write
    except ImportError:
        _write = None
    if _write is not None:
        return int(_write(path, frames, fps))
    cv2 = _cv2()
    path = Path(path)
    writer, n = None, 0
    try:
        for fr in frames:
            if writer is None:
                h, w = fr.shape[:2]
                writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
                if not writer.isOpened():
                    raise OSError(f"OpenCV could not open {path} for writing (mp4v)")
            writer.write(cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        if writer is not None:
            writer.release()
    return n
