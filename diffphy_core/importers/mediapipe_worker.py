"""MediaPipe Pose on one video, run by `mediapipe_env.run_worker` inside the MediaPipe environment.

This file is executed by that environment's own Python (mediapipe==0.10.21, numpy<2), never
imported by DiffPhy: mediapipe 0.10.21 cannot share a Python with jax 0.10.2 (numpy<2 against
numpy>=2). So it imports nothing but the standard library, numpy, cv2 and mediapipe.

    python mediapipe_worker.py VIDEO OUT.npz --frames T [--model-complexity 1]

Protocol, one line each on stdout (everything else MediaPipe prints goes to stderr):
    progress DONE TOTAL    after each frame
    done OUT.npz           the arrays are written
    error MESSAGE          a failure the worker understood (then a non-zero exit code)
OUT.npz holds the layout the `mediapipe-npz` importer reads: keypoints_2d_px (T,33,4: x px, y px,
z * width, visibility), world_landmarks_3d_m (T,33,4: metres, visibility), video_fps, width, height;
plus n_decoded and model. Frames without a detection are NaN.
"""
from __future__ import annotations

import argparse
import sys

N_LANDMARKS = 33


def emit(*words) -> None:
    print(*words, flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("video")
    p.add_argument("out")
    p.add_argument("--frames", type=int, required=True, help="frames to estimate (the caller's probe, or fewer)")
    p.add_argument("--model-complexity", type=int, default=1, choices=(0, 1, 2))
    a = p.parse_args(argv)
    try:
        import cv2
        import mediapipe as mp
        import numpy as np
    except ImportError as e:
        emit("error", f"cannot import {e.name} in {sys.executable}: {e}")
        return 3
    cap = cv2.VideoCapture(a.video)
    if not cap.isOpened():
        emit("error", f"OpenCV {cv2.__version__} in the MediaPipe environment cannot open {a.video}")
        return 4
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    total = max(int(a.frames), 0)
    kp = np.full((total, N_LANDMARKS, 4), np.nan)
    wl = np.full((total, N_LANDMARKS, 4), np.nan)
    w = h = 0
    n = 0
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=a.model_complexity) as pose:
        while n < total:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            h, w = frame.shape[:2]
            res = pose.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
            if res.pose_landmarks is not None and res.pose_world_landmarks is not None:
                kp[n] = [(lm.x * w, lm.y * h, lm.z * w, lm.visibility) for lm in res.pose_landmarks.landmark]
                wl[n] = [(lm.x, lm.y, lm.z, lm.visibility) for lm in res.pose_world_landmarks.landmark]
            n += 1
            emit("progress", n, total)
    cap.release()
    np.savez(a.out, keypoints_2d_px=kp[:n], world_landmarks_3d_m=wl[:n], video_fps=fps, width=w, height=h,
             n_decoded=n, model=f"mediapipe=={mp.__version__} solutions.pose model_complexity={a.model_complexity}")
    emit("done", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
