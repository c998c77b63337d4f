"""Studio parts that need no browser: the access-token gate (real HTTP and websocket requests
against a real viser server), capsule meshes, bad-frame ranges, upload format errors, the worker's
refusal of a second run, argument checks."""
from __future__ import annotations

import argparse
import dataclasses
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from app import auth, main, meshes, panels, studio, uploads, worker
from app.state import RunStatus
from diffphy_core import body, placement
from diffphy_core.errors import InputError

N_FRAMES = 12


def make_clip(folder: Path, T: int = N_FRAMES, fps: float = 30.0) -> Path:
    """A person walking slowly and swinging the arms, seen from 3.5 m: estimates.npz + video.mp4.

    The keypoints are exact projections of the body's landmarks (diffphy22 convention), so the
    kinematic track is clean and the ground easy to find.
    """
    import cv2

    from diffphy_core import body, camera, estimates, quat, skeleton

    folder.mkdir(parents=True, exist_ok=True)
    shape = body.make_body(1.75, 70.0)
    t = np.arange(T) / fps
    jq = np.tile(quat.identity((16,)), (T, 1, 1))
    ang = 0.5 * np.sin(2 * np.pi * t / (T / fps))
    for j, s in (("l_shoulder", 1.0), ("r_shoulder", -1.0)):
        jq[:, skeleton.JOINTS.index(j)] = quat.exp(np.stack([s * ang, 0 * ang, 0 * ang], -1))
    root = np.stack([0.2 * t, 0 * t, np.full(T, shape.standing_root_height_m)], -1)
    _, _, lm = body.forward_kinematics(shape, root, np.tile(quat.identity(), (T, 1)), jq)
    R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])  # rows: camera axes in the world
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = R
    cam_from_world[:3, 3] = -R @ np.array([3.5, 0.0, 1.0])
    lm_cam = camera.transform_points(cam_from_world, lm)
    W, H = 320, 240
    K = camera.default_intrinsics(W, H)
    px = camera.project(lm_cam, K)
    est = estimates.KinematicEstimates(fps=fps, image_size=(W, H), intrinsics=K, convention="diffphy22",
                                       keypoints_2d=px, confidence_2d=np.full((T, 22), 0.9), joints_3d=lm_cam,
                                       subject_height_m=1.75)
    estimates.save(est, folder / "estimates.npz")
    vw = cv2.VideoWriter(str(folder / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    for i in range(T):
        img = np.full((H, W, 3), 200, np.uint8)
        cv2.putText(img, f"frame {i}", (5, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
        vw.write(img)
    vw.release()
    return folder




@pytest.fixture
def token_server():
    import viser

    auth.require_token("s3cret-token")
    server = viser.ViserServer(host="127.0.0.1", port=8497, verbose=False)
    yield f"127.0.0.1:{server.get_port()}"
    server.stop()
    auth.require_token(None)


def _get(url, headers=None):
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_token_gate_refuses_without_and_admits_with_token(token_server):
    status, _, body_ = _get(f"http://{token_server}/")
    assert status == 403 and b"token" in body_
    assert _get(f"http://{token_server}/?token=wrong")[0] == 403
    status, headers, page = _get(f"http://{token_server}/?token=s3cret-token")
    assert status == 200 and b"<html" in page.lower()
    cookie = headers["Set-Cookie"].split(";")[0]
    assert cookie == "diffphy_token=s3cret-token" and "HttpOnly" in headers["Set-Cookie"]
    # the cookie admits the page's assets and the websocket upgrade
    assert _get(f"http://{token_server}/", {"Cookie": cookie})[0] == 200


def test_token_gate_blocks_the_websocket(token_server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    with pytest.raises(InvalidStatus) as e:
        connect(f"ws://{token_server}/", subprotocols=["viser-v1.1.1"], open_timeout=10)
    assert e.value.response.status_code == 403
    ws = connect(f"ws://{token_server}/", subprotocols=["viser-v1.1.1"], open_timeout=10,
                 additional_headers={"Cookie": "diffphy_token=s3cret-token"})
    ws.close()


def test_capsule_mesh_spans_its_segment_plus_radius():
    p0, p1, r = np.array([0.1, -0.2, 0.3]), np.array([0.4, 0.2, -0.1]), 0.05
    m = meshes.capsule_mesh(p0, p1, r)
    # every vertex lies at distance r from the segment (an independent point-segment distance)
    d = p1 - p0
    s = np.clip((m.vertices - p0) @ d / (d @ d), 0, 1)
    dist = np.linalg.norm(m.vertices - (p0 + s[:, None] * d), axis=1)
    np.testing.assert_allclose(dist, r, atol=1e-3 * r + 1e-9)
    # and both end caps are reached
    assert np.isclose(np.max((m.vertices - p0) @ d / np.linalg.norm(d)), np.linalg.norm(d) + r, atol=1e-6)


def test_body_meshes_cover_every_capsule():
    shape = body.make_body(1.6, 60.0)
    bm = meshes.body_meshes(shape)
    assert set(bm) == set(np.unique(shape.capsule_body).tolist())
    # the pelvis mesh's lowest point: the hip capsule's bottom (z 0.05 - r in the pelvis frame)
    v, _ = bm[0]
    sel = shape.capsule_body == 0
    lowest = min(min(ft[2], ft[5]) - r for ft, r in zip(shape.capsule_fromto_m[sel], shape.capsule_radius_m[sel]))
    assert np.isclose(v[:, 2].min(), lowest, atol=1e-5)


@pytest.mark.parametrize("frames, text", [([], "none"), ([3], "3"), ([3, 4, 5, 9], "3–5, 9"),
                                          ([0, 2, 4, 5], "0, 2, 4–5")])
def test_frame_ranges(frames, text):
    assert panels.frame_ranges(frames) == text


def test_unknown_upload_formats_are_explained(tmp_path):
    p = tmp_path / "clip.txt"
    p.write_text("hello")
    with pytest.raises(InputError, match="unknown estimates format"):
        uploads.load_any_estimates(p)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(InputError):
        uploads.load_any_estimates(bad)


def test_worker_refuses_a_second_run_and_cancels(monkeypatch):
    """A fake pipeline that runs until cancelled: the second start is refused, cancel ends it
    with the best-so-far result the pipeline returns."""
    from diffphy_core import pipeline

    started = threading.Event()

    seen = {}

    def fake_reconstruct(est, scene, body, settings, progress, cancel, **resume_kw):
        seen["settings"] = settings

        class P:
            window, n_windows, basin, iteration, loss, best_loss, qpos_frames = 0, 1, 0, 0, 2.0, 1.0, None
        while not cancel():
            progress(P())
            started.set()
            time.sleep(0.01)
        return "best-so-far"

    monkeypatch.setattr(pipeline, "reconstruct", fake_reconstruct)
    monkeypatch.setattr(pipeline, "continuity_warning", lambda result: "")
    done = []
    w = worker.ReconstructWorker(RunStatus(), threading.RLock(), lambda q: None, lambda r, e: done.append((r, e)))
    req = worker.RunRequest(est=None, scene=None, body=None, settings={"iterations": 2, "not_a_field": 1})
    assert w.start(req)
    assert started.wait(10)
    assert not w.start(req)
    t0 = time.time()
    w.cancel()
    w.join(5)
    assert time.time() - t0 < 1.0 and not w.running
    assert done == [("best-so-far", None)] and not w.status.running and w.status.updates >= 1
    assert w.status.loss_history[0] == 1.0 and "cancelled" in w.status.message
    # the fields the user did not touch are the ones the Advanced panel shows (the default preset),
    # not the paper constants that optimize.Settings() holds
    from diffphy_core import optimize

    shown = optimize.PRESETS[optimize.DEFAULT_PRESET]
    assert seen["settings"] == dataclasses.replace(shown, iterations=2)
    assert seen["settings"].window_steps == 101 and seen["settings"].kp == 1000.0


def test_video_without_estimates_is_refused(tmp_path):
    p = argparse.ArgumentParser()
    main.add_arguments(p)
    args = p.parse_args(["--video", str(tmp_path / "v.mp4")])
    with pytest.raises(InputError, match="needs its kinematic estimates"):
        main.open_session(args)
    assert main.main(["--video", str(tmp_path / "v.mp4")]) == 2


def test_rebase_moves_poses_and_landmarks_alike():
    """Changing the ground moves the root rigidly: forward kinematics of the moved poses must
    land on the rigidly moved landmarks (two independent paths)."""
    from scipy.spatial.transform import Rotation

    from app import core
    from app.state import Tracks
    from diffphy_core import quat

    rng = np.random.default_rng(0)
    shape = body.make_body(1.7, 65.0)
    T = 5
    q = np.zeros((T, 71))
    q[:, :3] = rng.normal(size=(T, 3))
    q[:, 3:7] = quat.normalize(rng.normal(size=(T, 4)))
    q[:, 7:] = quat.normalize(rng.normal(size=(T, 16, 4))).reshape(T, 64)
    lm = core.landmarks_of(shape, q)
    A = np.eye(4)
    A[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    A[:3, 3] = [0.5, -1.0, 2.0]
    B = np.eye(4)
    B[:3, :3] = Rotation.from_rotvec([-0.4, 0.1, 0.2]).as_matrix()
    B[:3, 3] = [0.0, 0.3, 1.4]
    tr = Tracks(est=None, body=shape, world_from_camera=A, estimated_world_from_camera=A, kin_qpos=q, kin_landmarks=lm)
    moved = core.rebase(tr, B)
    np.testing.assert_allclose(core.landmarks_of(shape, moved.kin_qpos), moved.kin_landmarks, atol=1e-9)
    # and the landmarks moved by B A^-1, computed here with scipy
    D = B @ np.linalg.inv(A)
    np.testing.assert_allclose(moved.kin_landmarks, lm @ D[:3, :3].T + D[:3, 3], atol=1e-9)


@pytest.fixture
def studio_no_browser(tmp_path):
    """A Studio on a real viser server, driven from Python (no browser)."""
    import viser

    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    session = Session.create(tmp_path / "proj", estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8493, verbose=False)
    st = studio.Studio(server, session, max_upload_bytes=1_000_000)
    st.tick()
    yield st, clip
    server.stop()


def test_ground_edits_move_the_tracks(studio_no_browser):
    from diffphy_core import metrics

    st, _ = studio_no_browser
    # the clip's person stands on the ground: the estimated ground puts the feet near z = 0
    feet = metrics.foot_points(st.tracks.body, st.tracks.kin_qpos)
    assert abs(np.nanmin(feet[..., 2])) < 0.05
    lm0 = st.tracks.kin_landmarks.copy()
    T = st.tracks.world_from_camera.copy()
    T[2, 3] += 0.25  # raise the camera 25 cm above the ground: the person rises with it
    st.session.set_ground(T)
    np.testing.assert_allclose(st.tracks.kin_landmarks - lm0, np.broadcast_to([0, 0, 0.25], lm0.shape), atol=1e-9)
    assert st.panels.ground_pos.value[2] == pytest.approx(T[2, 3], abs=1e-4)
    st.session.undo()
    np.testing.assert_allclose(st.tracks.kin_landmarks, lm0, atol=1e-9)
    st.tick()


def _notes(st) -> list:
    """The studio's notifications from now on, as (title, body, color)."""
    seen = []
    st.notify = lambda client, title, body, color="blue": seen.append((title, body, color))
    return seen


def _send(st, name: str, src: Path, kind: str) -> None:
    from viser import UploadedFile

    st._upload(None, UploadedFile(name, src.read_bytes()), kind)


def test_uploads_replace_or_keep_the_clip(studio_no_browser, tmp_path):
    from diffphy_core import estimates

    st, clip = studio_no_browser
    # too big for the limit
    with pytest.raises(InputError, match="upload limit"):
        st._upload(None, __import__("viser").UploadedFile("big.npz", b"x" * 1_000_001), "estimates")
    # new estimates of the same clip replace the old ones alone (the loaded video fits them)
    est = estimates.load(clip / "estimates.npz")
    est.subject_height_m = 1.6
    estimates.save(est, tmp_path / "new est.npz")
    _send(st, "../new est.npz", tmp_path / "new est.npz", "estimates")
    assert st.session.estimates_name == "inputs/new_est.npz" and st.session.video_name == "inputs/video.mp4"
    assert st.tracks.body.height_m == pytest.approx(1.6) and st.tracks.n_frames == N_FRAMES
    assert not st.pending
    st.tick()


def test_video_then_its_estimates_load_together(studio_no_browser, tmp_path):
    st, clip = studio_no_browser
    notes = _notes(st)
    new = make_clip(tmp_path / "new", T=20)  # named video.mp4 + estimates.npz, like the loaded clip
    _send(st, "video.mp4", new / "video.mp4", "video")
    assert st.tracks.n_frames == N_FRAMES and st.session.video_name == "inputs/video.mp4"
    assert set(st.pending) == {"video"} and "Waiting" in st.panels.files_info.content
    [(title, body, color)] = notes
    assert color == "yellow" and "waiting for its estimates" in title
    assert "20 frames" in body and f"{N_FRAMES} frames" in body and "Fix:" in body
    assert "ffmpeg -i video.mp4 -frames:v 12" in body  # the longer video could be trimmed to the estimates
    _send(st, "estimates.npz", new / "estimates.npz", "estimates")
    assert st.tracks.n_frames == 20 and not st.pending and "Waiting" not in st.panels.files_info.content
    assert notes[-1][0] == "Loaded"
    # the upload named like the clip in use went beside it: the old clip's files are intact
    assert st.session.video_name == "inputs/video_2.mp4" and st.session.estimates_name == "inputs/estimates_2.npz"
    assert (st.session.folder / "inputs" / "video.mp4").read_bytes() == (clip / "video.mp4").read_bytes()
    assert (st.session.folder / "inputs" / "estimates.npz").read_bytes() == (clip / "estimates.npz").read_bytes()
    st.tick()


def test_estimates_then_their_video_load_together(studio_no_browser, tmp_path):
    st, _ = studio_no_browser
    notes = _notes(st)
    new = make_clip(tmp_path / "new", T=20)
    _send(st, "walk.npz", new / "estimates.npz", "estimates")
    assert st.tracks.n_frames == N_FRAMES and set(st.pending) == {"estimates"}
    assert "waiting for its video" in notes[-1][0] and "20 frames" in notes[-1][1]
    _send(st, "walk.mp4", new / "video.mp4", "video")
    assert st.tracks.n_frames == 20 and not st.pending
    assert st.session.video_name == "inputs/walk.mp4" and st.session.estimates_name == "inputs/walk.npz"
    assert str(st.frames.video_path).endswith("inputs/walk.mp4")
    st.tick()


def test_a_mismatched_pair_explains_the_fix_and_keeps_the_previous_clip(studio_no_browser, tmp_path):
    st, clip = studio_no_browser
    st.session.set_bad_frames(3, 4)
    st._add_box(type("Ev", (), {"client": None})())
    before = (st.session.video_name, st.session.estimates_name, list(st.session.edits.bad_frames),
              len(st.session.edits.boxes), st.tracks.kin_qpos.copy())
    notes = _notes(st)
    # the same 0.8 s filmed at 60 fps: twice the frames of the 30 fps estimates waiting for it
    est30 = make_clip(tmp_path / "e30", T=24, fps=30.0)
    vid60 = make_clip(tmp_path / "v60", T=48, fps=60.0)
    _send(st, "mine.npz", est30 / "estimates.npz", "estimates")
    _send(st, "mine.mp4", vid60 / "video.mp4", "video")
    assert set(st.pending) == {"video", "estimates"}
    title, body, color = notes[-1]
    assert color == "yellow" and "mine.mp4" in title
    assert "48 frames" in body and "24 frames" in body and "resample the video" in body and "-r 30" in body
    # nothing of the clip in use was touched: inputs, edits, tracks
    after = (st.session.video_name, st.session.estimates_name, list(st.session.edits.bad_frames),
             len(st.session.edits.boxes), st.tracks.kin_qpos)
    assert after[:4] == before[:4] and np.array_equal(after[4], before[4])
    # the resampled video then completes the pair waiting since the first upload
    _send(st, "mine_30fps.mp4", make_clip(tmp_path / "v30", T=24, fps=30.0) / "video.mp4", "video")
    assert st.tracks.n_frames == 24 and not st.pending and st.session.estimates_name == "inputs/mine.npz"
    st.tick()


def test_estimate_button_and_camera_gizmo_set_the_ground(studio_no_browser):
    from types import SimpleNamespace

    from diffphy_core import quat

    st, _ = studio_no_browser
    st._estimate_ground(SimpleNamespace(client=None))
    assert st.session.edits.world_from_camera is not None
    np.testing.assert_allclose(st.session.edits.world_from_camera, st.tracks.estimated_world_from_camera)
    # a gizmo drag that ends at a new camera pose becomes the ground edit
    st.tick()
    g = st.view.ground_gizmo
    q = quat.normalize(np.array([0.9, 0.1, -0.2, 0.3]))
    g.position, g.wxyz = (0.1, -0.2, 1.9), q
    n = len(st.session._undo)
    st.on_ground_gizmo("update")  # mid-drag: nothing recorded yet
    assert len(st.session._undo) == n
    st.on_ground_gizmo("end")
    T = np.asarray(st.session.edits.world_from_camera)
    np.testing.assert_allclose(T[:3, 3], (0.1, -0.2, 1.9))
    np.testing.assert_allclose(T[:3, :3], quat.to_matrix(q), atol=1e-9)
    np.testing.assert_allclose(st.tracks.world_from_camera, T)


def _own_non_loopback_ip() -> str | None:
    """An IPv4 address of this machine other than 127.x (None when it has none)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.254", 9))  # UDP connect sends nothing: it only picks the route's interface
            ip = s.getsockname()[0]
        except OSError:
            return None
    return None if ip.startswith("127.") else ip


def _accepts(host: str, port: int) -> bool:
    import socket

    try:
        socket.create_connection((host, port), timeout=2).close()
        return True
    except OSError:
        return False


def test_binds_this_machine_only_by_default_and_warns_when_bound_elsewhere(tmp_path, capsys):
    clip = make_clip(tmp_path / "clip")
    p = argparse.ArgumentParser()
    main.add_arguments(p)
    base = ["--video", str(clip / "video.mp4"), "--estimates", str(clip / "estimates.npz"),
            "--project", str(tmp_path / "proj")]
    args = p.parse_args(base + ["--port", "8488"])
    assert args.host == "127.0.0.1"
    server, _, url = main.start(args, verbose=True)
    try:
        port = server.get_port()
        assert _accepts("127.0.0.1", port)
        ip = _own_non_loopback_ip()
        if ip is not None:  # another interface of this very machine must not reach it
            assert not _accepts(ip, port), ip
        assert "warning" not in capsys.readouterr().err
    finally:
        server.stop()
    for extra, needle in ((["--host", "0.0.0.0"], "without a token"), (["--host", "0.0.0.0", "--token", "t0k"], None)):
        server, _, url = main.start(p.parse_args(base + ["--port", "8489"] + extra), verbose=True)
        try:
            err = capsys.readouterr().err
            assert "warning: serving on 0.0.0.0" in err, err
            assert (needle in err) if needle else ("without a token" not in err), err
        finally:
            server.stop()
            auth.require_token(None)


def test_frames_go_out_at_most_12_per_second_while_a_run_computes(studio_no_browser):
    """Playback at 30 fps shows every frame when idle; while a run computes, the view sends at most
    STREAM_HZ_DURING_RUN frames a second and still follows the playback clock."""
    st, _ = studio_no_browser
    shown = []
    real = st.view.show_frame
    st.view.show_frame = lambda tr, ui, img: (shown.append((time.time(), ui.frame)), real(tr, ui, img))
    st.ui.fps, st.ui.playing = 30.0, True

    def play_for(seconds):
        shown.clear()
        t0 = time.time()
        while time.time() - t0 < seconds:
            st.tick()
            time.sleep(1 / 120)
        return list(shown)

    idle = play_for(1.0)
    st.ui.run.running = True
    try:
        busy = play_for(1.5)
    finally:
        st.ui.run.running = False
    assert len(idle) >= 20  # about 30 at 30 fps; a loaded CI core may drop a few
    assert 10 <= len(busy) <= 1.5 * studio.STREAM_HZ_DURING_RUN + 1, len(busy)
    gaps = np.diff([t for t, _ in busy])
    assert gaps.min() >= 1.0 / studio.STREAM_HZ_DURING_RUN - 0.01
    frames = [f for _, f in busy]
    # the playback clock ran on at 30 fps between sends (2-3 frames per gap, the 12-frame clip loops)
    assert all(a != b for a, b in zip(frames, frames[1:])), frames


def test_new_box_rests_on_the_ground_and_mjcf_downloads_as_xml(studio_no_browser):
    import io
    import zipfile

    from test_export_synth import make_result

    st, _ = studio_no_browser
    st._add_box(type("Ev", (), {"client": None})())
    b = st.session.edits.boxes[-1]
    assert b.center_m[2] == pytest.approx(b.half_size_m[2])  # bottom face at world z = 0
    st.tracks = dataclasses.replace(st.tracks, result=make_result(n_frames=N_FRAMES))
    sent = {}

    class Client:
        def send_file_download(self, name, data, save_immediately=False):
            sent[name] = data

    st._export(Client(), "mjcf")
    [(name, data)] = sent.items()
    assert sorted(zipfile.ZipFile(io.BytesIO(data)).namelist()) == ["motion.xml", "motion_qpos.npz"]


# ------------------------------------------------------------------ issue 16: studio rough edges
def _ev(client=None):
    from types import SimpleNamespace

    return SimpleNamespace(client=client)


def _user_moves(handle, value) -> None:
    """What a browser's move of a GUI field does on the server: the value, then the update
    callbacks with the sending client (programmatic sets call them with client None)."""
    from viser import GuiEvent

    handle._impl.value = value
    for cb in list(handle._impl.update_cb):
        cb(GuiEvent(client=object(), client_id=1, target=handle))


def _tick_until(st, cond, timeout_s: float = 10.0, what: str = "the condition"):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        st.tick()
        if cond():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


class _ScriptedRun:
    """Stands in for the worker's reconstruction: reports windows when the test says so, ends on
    cancel (or when told) with the given result."""

    def __init__(self, monkeypatch, result=None):
        self.next_window = threading.Semaphore(0)
        self.finish = threading.Event()
        self.result = result
        self.req = None
        run = self

        def fake(worker_self, req):
            run.req = req
            n = len(worker_self.status.window_starts)
            for k in range(n):
                while not run.next_window.acquire(timeout=0.02):
                    if worker_self._cancel.is_set() or run.finish.is_set():
                        return run.result

                class P:
                    window, n_windows, basin, iteration, loss, best_loss, qpos_frames = k, n, 0, 1, 2.0, 1.0, None
                worker_self._progress(P())
            run.finish.wait(30)
            return run.result

        monkeypatch.setattr(worker.ReconstructWorker, "_reconstruct", fake)


def test_timeline_follows_the_optimised_window_until_the_user_moves_it(studio_no_browser, monkeypatch):
    st, _ = studio_no_browser
    st.session.set_settings(window_steps=28, lookahead_s=2 / 30, sim_dt_s=0.005)  # 4-frame windows
    run = _ScriptedRun(monkeypatch)
    st.panels.frame.value = 11  # the user parked at the end of the clip
    st._start_run(_ev())
    starts, F = st.ui.run.window_starts, st.ui.run.window_frames
    from diffphy_core import optimize

    plan = optimize.plan_windows(N_FRAMES, 30.0, optimize.settings_with(st.session.edits.settings))
    assert starts == plan.starts == [0, 2, 4, 6, 7] and F == plan.frames == 4
    for k in range(3):
        run.next_window.release()
        _tick_until(st, lambda k=k: st.ui.run.window == k and st.ui.frame == starts[k] + F // 2, what=f"window {k}")
        assert st.panels.frame.value == starts[k] + F // 2  # the slider the browsers show moved too
        assert starts[k] <= st.ui.frame <= starts[k] + F
    # the user moves the slider during the run: from then on the timeline is theirs
    _user_moves(st.panels.frame, 1)
    run.next_window.release()
    _tick_until(st, lambda: st.ui.run.window == 3, what="window 3")
    for _ in range(5):
        st.tick()
    assert st.ui.frame == 1 and st.panels.frame.value == 1
    run.finish.set()
    st.worker.join(10)
    _tick_until(st, lambda: not st.ui.run.running, what="the run's end")


def test_time_range_reconstructs_only_its_frames(studio_no_browser):
    from test_export_synth import make_result

    from app import core
    from diffphy_core.session import Session

    st, _ = studio_no_browser
    p = st.panels
    assert (p.range_from.value, p.range_to.value) == (0, N_FRAMES - 1) and "Whole clip" in p.range_info.content
    req = st.run_request()
    assert req.first_frame == 0 and req.est.n_frames == N_FRAMES
    p.range_from.value, p.range_to.value = 3, 8
    assert "Frames 3–8" in p.range_info.content and "0.10–0.27 s" in p.range_info.content
    req = st.run_request()
    full = st.session.load_estimates()
    assert req.first_frame == 3 and req.est.n_frames == 6
    np.testing.assert_array_equal(req.est.keypoints_2d, full.keypoints_2d[3:9])  # est.slice, as --seconds cuts
    from diffphy_core import optimize

    plan = optimize.plan_windows(6, 30.0, optimize.settings_with({}))
    assert worker.window_plan(6, 30.0, {}) == (plan.starts, plan.frames)
    # a finished range run is shown over its frames; the rest of the clip has no physics body
    res = make_result(n_frames=6)
    st.ui.run.first_frame, st.ui.run.cancelled = 3, False
    st._on_done(res, None)
    tr = st.tracks
    assert tr.result is res and tr.result_start == 3
    assert np.isnan(tr.phys_qpos[:3]).all() and np.isnan(tr.phys_qpos[9:]).all()
    np.testing.assert_array_equal(tr.phys_qpos[3:9], res.qpos_frames)
    for frame, shown in ((1, False), (5, True)):
        st.panels.frame.value = frame
        st.tick()
        assert all(h.visible == shown for _, h in st.view._bodies["phys"]), frame
    assert "frames 3–8" in st.panels.results_info.content and "kinematic body only" in st.panels.results_info.content
    assert "| Physics |" in st.panels.metrics.content
    # the project remembers where the result starts
    tr2 = core.build_tracks(Session.open(st.session.folder))
    assert tr2.result_start == 3 and np.isnan(tr2.phys_qpos[0]).all()
    np.testing.assert_allclose(tr2.phys_qpos[3:9], res.qpos_frames)
    p.range_from.value, p.range_to.value = 5, 5
    assert "at least 2 frames" in p.range_info.content
    with pytest.raises(InputError, match="fewer than 2 frames"):
        st.run_request()


def _partial(seed: int = 1, n_frames: int = N_FRAMES):
    from test_export_synth import make_result

    r = make_result(n_frames=n_frames, seed=seed)
    r.settings.update(cancelled=True, frames_done=5)
    return r


def test_a_cancelled_rerun_keeps_the_complete_result(studio_no_browser, monkeypatch):
    from test_export_synth import make_result

    from diffphy_core.result import ReconstructionResult

    st, _ = studio_no_browser
    folder = st.session.folder
    # the first run ever is cancelled: its partial result is all there is, and says so
    run = _ScriptedRun(monkeypatch, result=_partial(seed=3))
    st._start_run(_ev())
    st.worker.cancel()
    st.worker.join(10)
    assert st.ui.run.cancelled and "cancelled" in st.ui.run.message
    assert st.tracks.result is run.result and "a cancelled run (no complete run yet)" in st.panels.results_info.content
    # a complete run replaces it
    complete = make_result(n_frames=N_FRAMES, seed=0)
    run = _ScriptedRun(monkeypatch, result=complete)
    st._start_run(_ev())
    run.finish.set()
    st.worker.join(10)
    assert not st.ui.run.cancelled and st.tracks.result is complete
    saved = ReconstructionResult.load(folder / "results" / "result.npz")
    np.testing.assert_allclose(saved.qpos_frames, complete.qpos_frames)
    # a re-run cancelled part-way streams its best frames, then the complete result comes back
    partial = _partial(seed=1)
    run = _ScriptedRun(monkeypatch, result=partial)
    st._start_run(_ev())
    st._on_best(partial.qpos_frames)  # what the stream showed while it ran
    assert np.allclose(st.tracks.phys_qpos, partial.qpos_frames)
    st.worker.cancel()
    st.worker.join(10)
    assert st.ui.run.cancelled
    assert st.tracks.result is complete and np.allclose(st.tracks.phys_qpos, complete.qpos_frames)
    np.testing.assert_allclose(ReconstructionResult.load(folder / "results" / "result.npz").qpos_frames,
                               complete.qpos_frames)  # the project's result file is untouched
    kept = ReconstructionResult.load(folder / studio.PARTIAL_RESULT)
    np.testing.assert_allclose(kept.qpos_frames, partial.qpos_frames)
    assert "complete result" in st.ui.run.message and studio.PARTIAL_RESULT in st.ui.run.message
    info = st.panels.results_info.content
    assert "the last complete run" in info and "cancelled partial run" in info and studio.PARTIAL_RESULT in info
    # the next complete run supersedes the partial
    run = _ScriptedRun(monkeypatch, result=make_result(n_frames=N_FRAMES, seed=2))
    st._start_run(_ev())
    run.finish.set()
    st.worker.join(10)
    assert not (folder / studio.PARTIAL_RESULT).exists() and "cancelled partial" not in st.panels.results_info.content


def test_a_reopened_project_says_which_result_is_loaded(tmp_path):
    from test_export_synth import make_result

    clip = make_clip(tmp_path / "clip")
    p = argparse.ArgumentParser()
    main.add_arguments(p)
    args = p.parse_args(["--video", str(clip / "video.mp4"), "--estimates", str(clip / "estimates.npz"),
                         "--project", str(tmp_path / "proj"), "--port", "8486"])
    server, st, _ = main.start(args, verbose=False)
    try:
        st.tick()
        assert st.panels.run_info.content == "No run yet: press Reconstruct."
        st.session.set_result(make_result(n_frames=N_FRAMES))
    finally:
        server.stop()
    # `diffphy-studio --project DIR` after a restart
    server, st, _ = main.start(p.parse_args(["--project", str(tmp_path / "proj"), "--port", "8487"]), verbose=False)
    try:
        st.tick()
        text = st.panels.run_info.content
        day = time.strftime("%Y-%m-%d")
        assert text.startswith(f"Loaded the result of {day}") and f"{N_FRAMES} frames" in text, text
        assert "complete run" in text and "best loss 1.5" in text and "No run yet" not in text
        assert "the last complete run" in st.panels.results_info.content
    finally:
        server.stop()


def test_metrics_table_has_ground_truth_rows_and_fits_the_panel(studio_no_browser):
    from test_export_synth import make_result

    from app import core

    st, clip = studio_no_browser
    st.tick()
    tr = st.tracks
    # a "reconstruction" that is the kinematic track itself, in the studio's scene
    res = dataclasses.replace(make_result(n_frames=N_FRAMES), body=tr.body, scene=st.run_request().scene,
                              intrinsics=tr.est.intrinsics, kin_qpos_frames=tr.kin_qpos, qpos_frames=tr.kin_qpos,
                              kin_landmarks_world=tr.kin_landmarks, landmarks_world=tr.kin_landmarks,
                              bad_frames=np.zeros(N_FRAMES, bool))
    st._on_done(res, None)
    st.tick()
    text = st.panels.metrics.content
    assert "MPJPE-G (mm)" not in text and "No ground truth" in text
    # the clip's own 3D joints as its ground truth (exact estimates): the MPJPE rows appear
    from app.main import attach_reference

    attach_reference(st.session, clip / "estimates.npz")
    st.tracks = core.build_tracks(st.session)
    st._metrics_text = None
    st.tick()
    text = st.panels.metrics.content
    table = [ln for ln in text.splitlines() if ln.startswith("|")]
    assert table[0] == "| Metric | Kinematic | Physics |"
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:4]] for ln in table[2:]}
    for label in ("MPJPE-G (mm)", "MPJPE (mm)", "PA-MPJPE (mm)", "2D error (px)", "Foot skate (%)",
                  "Largest jump (mm)", "Fell"):
        assert label in rows, (label, rows)
    assert rows["Largest jump (mm)"][0] == "–" and rows["Fell"][1] in ("yes", "no")  # physics-only rows
    assert float(rows["MPJPE-G (mm)"][0]) < 10.0  # the kinematic fit of exact estimates, in the camera frame
    assert all(len(ln) <= 50 for ln in table), table  # three narrow columns, not eleven
    # a reference of other frames is refused
    with pytest.raises(InputError, match="frames"):
        attach_reference(st.session, make_clip(Path(st.session.folder).parent / "other", T=20) / "estimates.npz")


def test_the_builtin_demo_has_its_ground_truth():
    from app import core

    s = main.demo_session()
    assert s.reference_path is not None and s.reference_path.exists()
    ref = s.load_reference()
    assert ref.n_frames == s.load_estimates().n_frames
    tr = core.build_tracks(s)
    assert tr.reference is not None


def test_advanced_fields_have_labels_units_and_hints():
    from diffphy_core import optimize

    defaults = optimize.PRESETS[optimize.DEFAULT_PRESET]
    names = {f.name for f in dataclasses.fields(optimize.Settings)}
    for name, (label, _step, _lo, hint) in panels.ADVANCED_FIELDS.items():
        assert name in names and not label.startswith(name) and label[0].isupper() and len(hint) > 20, name
        assert isinstance(getattr(defaults, name), (int, float))
    for name in ("w_root", "w_joint", "w_image", "w_limit", "w_slide", "w_smooth", "kp", "kd", "sim_dt_s"):
        assert "(" in panels.ADVANCED_FIELDS[name][0], name  # a unit
    assert panels.ADVANCED_FIELDS["w_root"][0].startswith("Root weight w_r")
    assert panels.ADVANCED_FIELDS["sim_dt_s"][0] == "Sim step (s)"
    choices = panels.ADVANCED_CHOICES
    assert choices["join"][1] == optimize.JOINS and choices["first_guess"][1] == optimize.FIRST_GUESSES
    assert choices["placement"][1] == placement.PLACEMENTS
    assert set(choices["mode"][1]) == {"auto", "sequential", "parallel"}
    for name, (_, options, hint) in choices.items():
        assert getattr(defaults, name) in options and hint


def test_advanced_dropdowns_set_the_settings(studio_no_browser):
    st, _ = studio_no_browser
    adv = st.panels.advanced
    assert adv["join"].value == "continuous" and adv["w_root"].label == "Root weight w_r (1/m²)"
    _user_moves(adv["join"], "soft")
    _user_moves(adv["basin_steps"], 3)
    assert st.session.edits.settings["join"] == "soft" and st.session.edits.settings["basin_steps"] == 3
    assert type(st.session.edits.settings["basin_steps"]) is int
    assert worker.window_plan(12, 30.0, st.session.edits.settings) is not None


def test_the_placement_dropdown_prepares_the_kinematic_track_again(tmp_path):
    """An estimator 10 % too far: by default the studio shows the person where the 2D keypoints put
    them (the clip's truth, 3.5 m - 0.2 m/s t from the camera); Placement "estimator" shows the
    estimator's distance; undo goes back."""
    import viser

    from diffphy_core import estimates
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    est = estimates.load(clip / "estimates.npz")
    centre = est.joints_3d.mean(1, keepdims=True)
    estimates.save(dataclasses.replace(est, joints_3d=est.joints_3d + 0.1 * centre), clip / "far.npz")
    session = Session.create(tmp_path / "proj", estimates_path=clip / "far.npz", video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8491, verbose=False)
    try:
        st = studio.Studio(server, session, max_upload_bytes=1_000_000)
        t = np.arange(st.tracks.n_frames) / 30.0

        def distance_error_m():
            cam = st.tracks.world_from_camera[:3, 3]
            d = np.linalg.norm(st.tracks.kin_landmarks.mean(1) - cam, axis=-1)
            return np.median(d - np.hypot(3.5 - 0.2 * t, 0.0)), d

        err, _ = distance_error_m()
        assert st.tracks.placement == "keypoints" and abs(err) < 0.05
        _user_moves(st.panels.advanced["placement"], "estimator")
        assert st.session.edits.settings["placement"] == "estimator" and st.tracks.placement == "estimator"
        err, _ = distance_error_m()
        assert err > 0.25  # 10 % of 3.5 m
        st.session.undo()
        err, _ = distance_error_m()
        assert st.tracks.placement == "keypoints" and abs(err) < 0.05
        st.tick()
    finally:
        server.stop()


def test_box_under_the_feet_of_this_frame(studio_no_browser):
    from diffphy_core import metrics

    st, _ = studio_no_browser
    tr = st.tracks
    st.panels.frame.value = 5
    st._box_under_feet(_ev())
    b = st.session.edits.boxes[-1]
    feet = metrics.foot_points(tr.body, tr.kin_qpos[5:6])[0].reshape(-1, 3)
    top = b.center_m[2] + b.half_size_m[2]
    assert top == pytest.approx(feet[:, 2].min(), abs=1e-9)
    lo, hi = np.asarray(b.center_m[:2]) - b.half_size_m[:2], np.asarray(b.center_m[:2]) + b.half_size_m[:2]
    assert (feet[:, :2] > lo).all() and (feet[:, :2] < hi).all()  # under both feet
    np.testing.assert_allclose(b.center_m[:2], (feet[:, :2].min(0) + feet[:, :2].max(0)) / 2)
    # feet 30 cm up (standing on something the ground estimate does not know): a box from the ground up to them
    q = tr.kin_qpos.copy()
    q[:, 2] += 0.3
    st.tracks = dataclasses.replace(tr, kin_qpos=q)
    st._box_under_feet(_ev())
    b = st.session.edits.boxes[-1]
    assert b.center_m[2] - b.half_size_m[2] == pytest.approx(0.0, abs=1e-9)
    assert b.center_m[2] + b.half_size_m[2] == pytest.approx(feet[:, 2].min() + 0.3, abs=1e-9)
    st.session.undo()
    st.tick()


def _mediapipe_arrays(est) -> tuple[np.ndarray, np.ndarray]:
    """MediaPipe's raw arrays (33 image landmarks px + visibility, 33 hip-centred world landmarks)
    of exact diffphy22 estimates, each BlazePose point from the landmark it maps to."""
    from diffphy_core import skeleton

    T = est.n_frames
    lm3, lm2 = est.joints_3d, est.keypoints_2d
    names = skeleton.BLAZEPOSE33
    src = {names.index("nose"): skeleton.LANDMARKS.index("nose")}
    for ours, theirs in skeleton.CONVENTION_MAPS["blazepose33"].items():
        if ours == "pelvis":
            continue
        for n in theirs:
            src[names.index(n)] = skeleton.LANDMARKS.index(ours)
    idx = np.array([src.get(i, skeleton.LANDMARKS.index("nose")) for i in range(len(names))])
    kp = np.concatenate([lm2[:, idx], np.zeros((T, 33, 1)), np.full((T, 33, 1), 0.9)], -1)
    hips = lm3[:, [skeleton.LANDMARKS.index("l_hip"), skeleton.LANDMARKS.index("r_hip")]].mean(1, keepdims=True)
    wl = np.concatenate([lm3[:, idx] - hips, np.full((T, 33, 1), 0.9)], -1)
    return kp, wl


#: a stand-in for the MediaPipe environment's python (tests/test_mediapipe_env.py has the idea):
#: it answers like mediapipe_worker.py with the arrays in $DIFFPHY_FAKE_MEDIAPIPE
FAKE_MEDIAPIPE = """
import os, sys
import numpy as np
args = sys.argv[1:]
if args[:1] == ["-c"]:
    print("0.10.21 1.26.4")
    sys.exit(0)
video, out, T = args[1], args[2], int(args[args.index("--frames") + 1])
z = np.load(os.environ["DIFFPHY_FAKE_MEDIAPIPE"])
for i in range(T):
    print("progress", i + 1, T, flush=True)
np.savez(out, keypoints_2d_px=z["kp"][:T], world_landmarks_3d_m=z["wl"][:T], video_fps=30.0, width=320,
         height=240, n_decoded=T)
print("done", out, flush=True)
"""


@pytest.mark.skipif(__import__("os").name == "nt", reason="the stand-in python is a #! script")
def test_estimate_from_a_video_uploaded_alone(studio_no_browser, tmp_path, monkeypatch):
    import stat
    import sys

    from diffphy_core import estimates
    from diffphy_core.importers import mediapipe_env

    st, _ = studio_no_browser
    notes = _notes(st)
    new = make_clip(tmp_path / "new", T=20)
    kp, wl = _mediapipe_arrays(estimates.load(new / "estimates.npz"))
    np.savez(tmp_path / "arrays.npz", kp=kp, wl=wl)
    env = tmp_path / "fake-env"
    py = mediapipe_env.env_python(env)
    py.parent.mkdir(parents=True)
    py.write_text(f"#!{sys.executable}\n" + FAKE_MEDIAPIPE)
    py.chmod(py.stat().st_mode | stat.S_IXUSR)
    (env / mediapipe_env.MARKER).write_text("{}")
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(env))
    monkeypatch.setenv("DIFFPHY_FAKE_MEDIAPIPE", str(tmp_path / "arrays.npz"))
    assert st.panels.estimate_video.disabled  # nothing to estimate yet
    _send(st, "walk.mp4", new / "video.mp4", "video")  # 20 frames: not the loaded clip's 12, so it waits
    assert set(st.pending) == {"video"} and not st.panels.estimate_video.disabled
    assert "Estimate from video" in st.panels.files_info.content
    seen = []
    real = st._on_estimate_progress
    monkeypatch.setattr(st, "_on_estimate_progress", lambda a, b: (seen.append((a, b)), real(a, b)))
    st.estimator._on_progress = st._on_estimate_progress
    st._start_estimate(_ev())
    st.estimator.join(60)
    assert seen[-1] == (20, 20) and len(seen) == 20
    assert not st.pending and st.tracks.n_frames == 20, notes
    assert st.session.video_name == "inputs/walk.mp4" and st.session.estimates_name == "inputs/walk_mediapipe.npz"
    assert st.tracks.est.convention == "blazepose33" and notes[-1][0] == "Loaded"
    assert st.panels.estimate_video.disabled and not st.panels.estimate_progress.visible
    st.tick()


def test_plausibility_warnings_of_the_clip_are_shown(tmp_path):
    import viser

    from diffphy_core import estimates
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    est = estimates.load(clip / "estimates.npz")
    est.keypoints_2d[2:4, :, 0] += 2000.0  # the subject out of view in frames 2-3
    estimates.save(est, clip / "estimates.npz")
    session = Session.create(tmp_path / "proj", estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8485, verbose=False)
    try:
        st = studio.Studio(server, session)
        st.tick()
        ws = st.tracks.warnings  # out of view, and (the 2D centre leaps 2000 px) a jump marked bad
        assert [(w.check, w.frames) for w in ws] == [("offscreen_2d", ((2, 3),)), ("jump", ((2, 3),))]
        text = st.panels.warnings.content
        assert text.startswith("**2 warnings:**") and all(f"- {w}" in text for w in ws)
        assert "2 plausibility warnings (Files tab)" in st.panels.results_info.content
    finally:
        server.stop()


def test_frames_with_left_and_right_exchanged_are_named_in_the_warnings(tmp_path):
    import viser

    from diffphy_core import estimates, side_swaps
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    est = estimates.load(clip / "estimates.npz")
    swapped = np.zeros(est.n_frames, bool)
    swapped[4:8] = True
    estimates.save(side_swaps.exchanged(est, swapped), clip / "estimates.npz")
    session = Session.create(tmp_path / "proj", estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    server = viser.ViserServer(host="127.0.0.1", port=8486, verbose=False)
    try:
        st = studio.Studio(server, session)
        st.tick()
        assert [(w.check, w.frames) for w in st.tracks.warnings] == [("side_swap", ((4, 7),))]
        assert "exchange the body's left and right in 4 frames" in st.panels.warnings.content
    finally:
        server.stop()


def test_the_project_keeps_its_ground_truth_until_the_inputs_change(tmp_path):
    from diffphy_core.session import Session

    clip = make_clip(tmp_path / "clip")
    s = Session.create(tmp_path / "proj", estimates_path=clip / "estimates.npz", reference_path=clip / "estimates.npz")
    assert s.reference_name == "inputs/estimates.npz"  # the same file as the estimates: one copy
    again = Session.open(tmp_path / "proj")
    assert again.reference_name == s.reference_name and again.load_reference().n_frames == N_FRAMES
    other = make_clip(tmp_path / "other", T=20)
    again.set_inputs(estimates_path=other / "estimates.npz")
    assert again.reference_name is None and again.load_reference() is None
    assert Session.open(tmp_path / "proj").reference_name is None


def test_a_finished_run_says_how_much_search_it_took(monkeypatch):
    """The worker's status after a run: its time and, as `diffphy reconstruct` prints them, the
    points the search evaluated and the calls made for them, read from the result's settings."""
    from diffphy_core import pipeline

    class Result:
        settings = {"cancelled": False, "evaluations": 120, "objective_calls": 31, "guarded_windows": [],
                    "window_work": [{"window": 0, "seconds": 2.5, "calls": 14}, {"window": 1, "seconds": 3.5, "calls": 17}]}

    monkeypatch.setattr(pipeline, "reconstruct", lambda *a, **k: Result())
    monkeypatch.setattr(pipeline, "continuity_warning", lambda result: "")
    w = worker.ReconstructWorker(RunStatus(), threading.RLock(), lambda q: None, lambda r, e: None)
    assert w.start(worker.RunRequest(est=None, scene=None, body=None, settings={}))
    w.join(10)
    assert not w.status.running and w.status.message.startswith("done in ")
    assert "(120 points evaluated in 31 calls)" in w.status.message
    assert "windows: 2 in 2.5-3.5 s (median 3.0 s), 14-17 calls each (median 15.5)" in w.status.message
