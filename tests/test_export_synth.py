"""Synthetic ReconstructionResults for the exporter tests (procedural motion, no optimiser), and
checks that the synthetic data is what the other tests assume it is."""
from __future__ import annotations

import numpy as np

from diffphy_core import body as body_mod
from diffphy_core import quat, skeleton
from diffphy_core.result import ReconstructionResult
from diffphy_core.scene import Box, Scene

GROUPS = ("l_foot", "r_foot", "body", "box:chair")


def smooth_rotvecs(times_s: np.ndarray, seed: int, amplitude: float = 0.8) -> np.ndarray:
    """(T, 16, 3) rotation vectors: per joint axis a sinusoid inside that axis' anatomical range."""
    rng = np.random.default_rng(seed)
    lim = skeleton.joint_limits_array()  # (16, 3, 2)
    mid = lim.mean(-1)
    half = 0.5 * (lim[..., 1] - lim[..., 0])
    freq = rng.uniform(0.3, 1.5, size=(16, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(16, 3))
    return mid + amplitude * half * np.sin(2 * np.pi * freq * times_s[:, None, None] + phase)


def procedural_qpos(shape, times_s: np.ndarray, seed: int) -> np.ndarray:
    """(T, 71) walking-ish motion: root travels ~1 m/s, yaws and bobs; joints swing within limits."""
    t = times_s
    rv = smooth_rotvecs(t, seed)
    jq = quat.exp(rv)
    yaw = 0.6 * np.sin(0.7 * t) + 0.4 * t
    tilt = 0.15 * np.sin(1.3 * t)
    root_rv = np.stack([tilt, 0.5 * tilt, yaw], -1)
    rq = quat.exp(root_rv)
    pos = np.stack([1.0 * t, 0.3 * np.sin(0.9 * t), shape.standing_root_height_m + 0.03 * np.sin(6 * t)], -1)
    return np.concatenate([pos, rq, jq.reshape(len(t), 64)], -1)


def make_result(n_frames: int = 24, fps: float = 30.0, steps_per_frame: int = 10, seed: int = 0,
                boxes: bool = True) -> ReconstructionResult:
    shape = body_mod.make_body(1.68, 63.0)
    times = np.arange(n_frames) / fps
    q_phys = procedural_qpos(shape, times, seed)
    q_kin = procedural_qpos(shape, times, seed + 1)
    _, _, lm_phys = body_mod.forward_kinematics(shape, q_phys[:, :3], q_phys[:, 3:7], q_phys[:, 7:].reshape(-1, 16, 4))
    _, _, lm_kin = body_mod.forward_kinematics(shape, q_kin[:, :3], q_kin[:, 3:7], q_kin[:, 7:].reshape(-1, 16, 4))

    dt = 1.0 / (fps * steps_per_frame)
    S = n_frames * steps_per_frame
    ts = np.arange(S) * dt
    rng = np.random.default_rng(seed + 7)
    amp = rng.uniform(1, 80, size=48)
    ph = rng.uniform(0, 2 * np.pi, size=48)
    tau = amp * np.sin(2 * np.pi * 1.7 * ts[:, None] + ph)
    C = len(GROUPS)
    w = shape.mass_kg * 9.81
    force = np.zeros((S, C, 3))
    cop = np.full((S, C, 3), np.nan)
    # left foot on the ground in the first 60% of the clip, right foot always, chair never
    on_l = ts < 0.6 * ts[-1]
    force[on_l, 0, 2] = 0.5 * w * (1 + 0.3 * np.sin(9 * ts[on_l]))
    force[on_l, 0, 0] = 20 * np.sin(5 * ts[on_l])
    force[:, 1, 2] = 0.6 * w * (1 + 0.2 * np.cos(7 * ts))
    force[:, 1, 1] = -15 * np.cos(3 * ts)
    force[:, 2, 2] = np.where(np.sin(20 * ts) > 0.9, 30.0, 0.0)  # brief body contacts
    cop[on_l, 0] = np.stack([0.1 * ts[on_l], 0.1 + 0.01 * np.sin(4 * ts[on_l]), 0 * ts[on_l]], -1)
    cop[:, 1] = np.stack([0.1 * ts + 0.05, -0.1 + 0.02 * np.cos(5 * ts), 0 * ts], -1)
    body_on = force[:, 2, 2] > 0
    cop[body_on, 2] = [0.3, 0.0, 0.0]

    T_wc = np.eye(4)
    T_wc[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)  # camera looks along world +y
    T_wc[:3, 3] = [0.5, -4.0, 1.2]
    scene = Scene(world_from_camera=T_wc, friction=0.8,
                  boxes=[Box(center_m=(1.5, 0.4, 0.25), quat_wxyz=tuple(quat.exp(np.array([0, 0, 0.5]))),
                             half_size_m=(0.25, 0.2, 0.25), name="chair"),
                         Box(center_m=(-1.0, -0.5, 0.1), half_size_m=(0.3, 0.3, 0.1), name="step")] if boxes else [])
    return ReconstructionResult(
        fps=fps, sim_dt_s=dt, body=shape, scene=scene, intrinsics=np.array([1000.0, 1000.0, 640, 360]),
        image_size=(1280, 720), kin_qpos_frames=q_kin, qpos_frames=q_phys, qpos_steps=np.repeat(q_phys, steps_per_frame, 0),
        qvel_steps=np.zeros((S, 54)), landmarks_world=np.asarray(lm_phys), kin_landmarks_world=np.asarray(lm_kin),
        joint_torques_nm=tau, contact_force_n=force, contact_cop_m=cop, contact_groups=GROUPS,
        loss_history=np.array([3.0, 2.0, 1.5]), bad_frames=np.arange(n_frames) % 7 == 3, settings={"seed": seed})


def test_synthetic_joints_stay_within_limits_and_move():
    t = np.arange(100) / 30.0
    rv = smooth_rotvecs(t, 3)
    lim = skeleton.joint_limits_array()
    assert np.all(rv >= lim[None, ..., 0] - 1e-12) and np.all(rv <= lim[None, ..., 1] + 1e-12)
    assert np.all(rv.std(0) > 0.01)  # every DoF actually moves


def test_synthetic_result_round_trips_through_npz(tmp_path):
    r = make_result(n_frames=10)
    r.save(tmp_path / "result.npz")
    back = ReconstructionResult.load(tmp_path / "result.npz")
    assert np.allclose(back.qpos_frames, r.qpos_frames)
    assert back.contact_groups == GROUPS
    assert len(back.scene.boxes) == 2
    # landmarks at rest-height pelvis: the synthetic pelvis landmark is the root position
    assert np.allclose(r.landmarks_world[:, skeleton.LANDMARKS.index("pelvis")], r.qpos_frames[:, :3])
