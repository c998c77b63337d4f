"""The studio in a real headless Chromium (Playwright driving Debian's /usr/bin/chromium).

One studio server for the module, on a tiny synthetic clip made here (12 frames, 320x240), so the
short reconstruction at the end stays short. Screenshots go to tests/artifacts/studio/.
"""
from __future__ import annotations

import argparse
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_studio_app import make_clip  # pytest puts tests/ on sys.path (no package, no conftest)

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts" / "studio"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
N_FRAMES = 12


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    if not CHROMIUM.exists():
        pytest.skip("no /usr/bin/chromium (install it with `apt-get install -y chromium`)")
    pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")
    from app import main

    tmp = tmp_path_factory.mktemp("studio")
    clip = make_clip(tmp / "clip")
    p = argparse.ArgumentParser()
    main.add_arguments(p)
    args = p.parse_args(["--video", str(clip / "video.mp4"), "--estimates", str(clip / "estimates.npz"),
                         "--project", str(tmp / "project"), "--port", "8471"])
    server, st, url = main.start(args, verbose=False)
    stop = threading.Event()
    loop = threading.Thread(target=main.loop, args=(st, stop), daemon=True)
    loop.start()
    if ARTIFACTS.exists():
        shutil.rmtree(ARTIFACTS)
    ARTIFACTS.mkdir(parents=True)
    yield st, url
    st.worker.cancel()
    st.worker.join(60)
    stop.set()
    loop.join(5)
    server.stop()


@pytest.fixture(scope="module")
def browser_context(studio):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        yield browser.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
        browser.close()


@pytest.fixture(scope="module")
def page(studio, browser_context):
    _, url = studio
    pg = browser_context.new_page()
    _open(pg, url, studio[0])
    return pg


def _open(pg, url, st):
    pg.goto(url)
    pg.get_by_text("Video frame").first.wait_for(timeout=60_000)
    _wait(lambda: len(st.server.get_clients()) > 0, 30, "the browser to connect")
    time.sleep(2.0)  # first render (software WebGL)


def _wait(cond, timeout_s: float, what: str, poll_s: float = 0.1):
    t0 = time.time()
    while time.time() - t0 < timeout_s:
        if cond():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _shot(pg, name: str) -> bytes:
    data = pg.screenshot(path=str(ARTIFACTS / f"{name}.png"))
    return data


def _canvas_pixels(png: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


def _tab(pg, name: str) -> None:
    pg.get_by_role("tab", name=name).click()
    time.sleep(0.3)


def test_page_loads_the_clip(studio, page):
    st, _ = studio
    png = _shot(page, "01_loaded")
    img = _canvas_pixels(png)
    assert img.shape[0] == 900 and img.std() > 5  # something is drawn, not a blank page
    assert page.get_by_text("Frame").first.is_visible()
    assert st.tracks.n_frames == N_FRAMES


def test_timeline_moves_the_body(studio, page):
    st, _ = studio
    before = st.view.body_pose_of("kin").copy()
    shot0 = _canvas_pixels(_shot(page, "02_frame0"))
    slider = page.get_by_role("slider").first
    slider.focus()
    for _ in range(8):
        page.keyboard.press("ArrowRight")
    _wait(lambda: st.ui.frame == 8, 10, "the frame slider to reach frame 8")
    # the pelvis sent to the browser is the kinematic track's root at frame 8
    target = st.tracks.kin_qpos[8, :3]
    _wait(lambda: np.allclose(st.view.body_pose_of("kin"), target, atol=1e-6), 10, "the body to reach frame 8")
    # the clip's pelvis walks at 0.2 m/s: 8 frames at 30 fps are 5.3 cm
    moved = np.linalg.norm(st.view.body_pose_of("kin") - before)
    assert 0.03 < moved < 0.09, moved
    time.sleep(1.0)
    shot8 = _canvas_pixels(_shot(page, "03_frame8"))
    assert np.abs(shot8.astype(int) - shot0.astype(int)).mean() > 0.05


def test_mark_a_frame_bad(studio, page):
    st, _ = studio
    _tab(page, "Edit")
    page.get_by_role("button", name="Mark frame bad (B)").click()
    _wait(lambda: st.ui.frame in st.session.edits.bad_frames, 10, "the frame to be marked bad")
    _wait(lambda: page.get_by_text("Bad frames:").first.is_visible(), 5, "the bad-frame list")
    # the keyboard shortcut B marks the current frame too
    st.panels.frame.value = 3
    _wait(lambda: st.ui.frame == 3, 5, "frame 3")
    page.mouse.click(300, 600)  # focus the 3D view, not a text field
    page.keyboard.press("b")
    _wait(lambda: 3 in st.session.edits.bad_frames, 10, "the B key to mark frame 3")
    st.session.undo()
    assert 3 not in st.session.edits.bad_frames
    st.panels.frame.value = 8
    _wait(lambda: st.ui.frame == 8, 5, "frame 8")
    # the edit is autosaved and undoable
    from diffphy_core.session import Session

    assert st.ui.frame in Session.open(st.session.folder).edits.bad_frames
    _shot(page, "04_bad_frame")


def _z_extent(shape, body_index: int) -> float:
    """Vertical extent (m) of a body's capsules at rest, from the shape's numbers."""
    sel = shape.capsule_body == body_index
    ft, r = shape.capsule_fromto_m[sel], shape.capsule_radius_m[sel]
    return float(np.max(np.maximum(ft[:, 2], ft[:, 5]) + r) - np.min(np.minimum(ft[:, 2], ft[:, 5]) - r))


def test_height_field_reshapes_the_body(studio, page):
    st, _ = studio
    neck = 4  # head + neck: scaled by the height (the long bones follow the measured estimates)
    before = _z_extent(st.tracks.body, neck)
    _tab(page, "Edit")
    field = page.get_by_label("Height (m)")
    field.fill("1.5")
    field.press("Enter")
    _wait(lambda: abs(st.tracks.body.height_m - 1.5) < 1e-9, 10, "the body to take the new height")
    assert abs(st.session.edits.height_m - 1.5) < 1e-9
    want = _z_extent(st.tracks.body, neck)
    assert want < before - 0.02
    # the capsule meshes sent to the browser are rebuilt from the new shape
    _wait(lambda: abs(st.view.mesh_extent_z("kin", neck) - want) < 2e-3, 10, "the rebuilt meshes")
    time.sleep(0.5)
    _shot(page, "04b_height_1.5")
    st.session.undo()
    _wait(lambda: abs(st.tracks.body.height_m - 1.75) < 1e-9, 10, "undo of the height")


def test_add_and_drag_a_box(studio, page):
    st, _ = studio
    _tab(page, "Edit")
    page.get_by_role("button", name="Add box").click()
    _wait(lambda: len(st.session.edits.boxes) == 1, 10, "a box to be added")
    _wait(lambda: st.view.box_gizmo is not None and st.view.box_gizmo.visible, 10, "the box gizmo")
    start = np.asarray(st.session.edits.boxes[0].center_m)
    client = next(iter(st.server.get_clients().values()))
    # look straight down at the box so its gizmo's x arrow is easy to find on screen (the arrow
    # runs from 0.35 to 0.5 m at gizmo scale 0.5; nearer the centre is the rotation ring)
    client.camera.position = (start[0], start[1] - 0.01, start[2] + 3.0)
    client.camera.look_at = tuple(start)
    time.sleep(1.5)
    box = page.locator("canvas").first.bounding_box()
    cam = client.camera
    px = _project_to_canvas(cam, start + np.array([0.43, 0.0, 0.0]), box)
    _shot(page, "05_box_added")
    page.mouse.move(px[0] - 3, px[1])
    page.mouse.move(*px, steps=3)
    page.mouse.down()
    for k in range(1, 5):  # each move re-renders (about 1 s with software WebGL): keep them few
        page.mouse.move(px[0] + 20 * k, px[1])
    page.mouse.up()
    _wait(lambda: not np.allclose(st.session.edits.boxes[0].center_m, start), 10, "the drag to move the box")
    moved = np.asarray(st.session.edits.boxes[0].center_m) - start
    assert abs(moved[0]) > 0.05 and abs(moved[2]) < 1e-6, moved  # along the x arrow only
    time.sleep(0.5)
    _shot(page, "06_box_dragged")


def _project_to_canvas(cam, point_world, canvas_box):
    """Screen pixel of a world point for viser's camera (OpenCV axes in the camera frame)."""
    from diffphy_core import quat

    R = quat.to_matrix(np.asarray(cam.wxyz, np.float64))
    p_cam = R.T @ (np.asarray(point_world) - np.asarray(cam.position))
    h, w = canvas_box["height"], canvas_box["width"]
    f = 0.5 * h / np.tan(cam.fov / 2.0)
    return (canvas_box["x"] + w / 2 + f * p_cam[0] / p_cam[2], canvas_box["y"] + h / 2 + f * p_cam[1] / p_cam[2])


def test_a_bad_upload_is_refused_and_keeps_the_state(studio, page, tmp_path):
    st, _ = studio
    before_tracks, before_name = st.tracks, st.session.estimates_name
    bad = tmp_path / "evil name.npz"
    bad.write_bytes(b"this is not an npz file")
    _tab(page, "Files")
    page.locator("input[type=file]").nth(1).set_input_files(str(bad))
    page.get_by_text("Not applied").first.wait_for(timeout=30_000)
    assert st.tracks is before_tracks and st.session.estimates_name == before_name
    stored = st.session.folder / "inputs" / "uploads" / "evil_name.npz"
    assert stored.exists()  # kept for inspection, inside the project, under a safe name
    _shot(page, "06b_bad_upload")


@pytest.fixture(scope="module")
def page_b(studio, browser_context):
    """A second tab on the same studio (same browser, same project); returns (page, its client)."""
    st, url = studio
    before = set(st.server.get_clients())
    pg = browser_context.new_page()
    pg.goto(url)
    pg.get_by_text("Video frame").first.wait_for(timeout=60_000)
    _wait(lambda: set(st.server.get_clients()) - before, 30, "the second tab to connect")
    (cid,) = set(st.server.get_clients()) - before
    time.sleep(2.0)
    return pg, st.server.get_clients()[cid]


def test_two_tabs_see_the_same_state(studio, page, page_b):
    """Edits made in tab A (a box, a bad frame, the ground) show in tab B's fields, and the
    reverse: both tabs are views of one session."""
    st, _ = studio
    pb, _ = page_b
    _tab(page, "Edit")
    _tab(pb, "Edit")
    n_undo = len(st.session._undo)
    # a box added in A is listed in B's box dropdown
    n = len(st.session.edits.boxes)
    page.get_by_role("button", name="Add box").click()
    want = f"{n}: box{n + 1}"
    _wait(lambda: pb.get_by_label("Box", exact=True).input_value() == want, 15, f"tab B to list {want!r}")
    # a frame marked bad in A is listed in B
    st.panels.frame.value = 5
    _wait(lambda: st.ui.frame == 5, 5, "frame 5")
    page.get_by_role("button", name="Mark frame bad (B)").click()
    _wait(lambda: 5 in st.session.edits.bad_frames, 10, "frame 5 to be marked bad")
    want_bad = panels_ranges(st.session.edits.bad_frames)
    _wait(lambda: f"Bad frames: {want_bad}" in pb.inner_text("body"), 15, f"tab B to show bad frames {want_bad}")
    # the ground moved in A (camera x position field) shows in B, and an edit in B shows in A
    x = round(float(st.tracks.world_from_camera[0, 3]) + 0.3, 2)
    field = page.get_by_label("Camera position (m)")
    field.fill(f"{x}")
    field.press("Enter")
    _wait(lambda: st.session.edits.world_from_camera is not None
          and abs(st.session.edits.world_from_camera[0][3] - x) < 1e-9, 15, "the ground edit")
    _wait(lambda: abs(float(pb.get_by_label("Camera position (m)").input_value()) - x) < 1e-9, 15,
          "tab B's camera position")
    hb = pb.get_by_label("Height (m)")
    hb.fill("1.6")
    hb.press("Enter")
    _wait(lambda: abs(st.tracks.body.height_m - 1.6) < 1e-9, 15, "the height set in tab B")
    _wait(lambda: page.get_by_label("Height (m)").input_value() == "1.6", 15, "tab A's height field")
    _shot(pb, "06c_tab_b")
    while len(st.session._undo) > n_undo:  # leave the project as the tests before found it
        st.session.undo()
    _wait(lambda: pb.get_by_label("Box", exact=True).input_value() != want, 15, "tab B to drop the undone box")


def panels_ranges(frames) -> str:
    from app import panels

    return panels.frame_ranges(frames)


def test_short_reconstruction_streams_progress(studio, page, page_b):
    st, _ = studio
    pb, client_b = page_b
    st.session.set_settings(window_steps=40, overlap_frames=2, basin_steps=1, iterations=2, sim_dt_s=0.005)
    _tab(page, "Reconstruct")
    _tab(pb, "Reconstruct")
    page.get_by_role("button", name="Reconstruct").first.click()
    _wait(lambda: st.ui.run.running, 10, "the run to start")
    thread = st.worker._thread
    # a second run cannot start while one runs: the button is disabled in both tabs, and a press
    # that reaches the server anyway (a tab that had not heard yet) is refused with a message
    _wait(lambda: page.get_by_role("button", name="Reconstruct").first.is_disabled(), 10, "the button to disable")
    _wait(lambda: pb.get_by_role("button", name="Reconstruct").first.is_disabled(), 10, "tab B's button to disable")
    from types import SimpleNamespace

    st._start_run(SimpleNamespace(client=client_b))
    pb.get_by_text("Already running").first.wait_for(timeout=15_000)
    assert pb.get_by_text("another tab").first.is_visible()
    assert st.worker._thread is thread and st.ui.run.running  # the first run goes on, alone
    _shot(pb, "06d_tab_b_refused")
    seen = []
    t0 = time.time()
    while st.ui.run.running and time.time() - t0 < 600:
        seen.append(st.ui.run.updates)
        time.sleep(0.5)
    assert not st.ui.run.running, "the reconstruction did not finish in 10 minutes"
    assert st.ui.run.error is None, st.ui.run.error
    assert st.ui.run.updates >= 2 and len(set(seen)) >= 2, seen  # progress arrived while it ran
    _wait(lambda: st.tracks.result is not None, 10, "the result")
    assert st.session.result_path.exists()
    time.sleep(1.0)
    _shot(page, "07_reconstructed")
    assert page.get_by_text("done").first.is_visible()


def test_download_arrives_and_parses(studio, page):
    st, _ = studio
    if "npz" not in st.exporters:
        pytest.skip("the npz exporter is not in diffphy_core.export.EXPORTERS")
    if st.tracks.result is None:
        pytest.skip("needs the reconstruction of the previous test")
    _tab(page, "Results")
    # the metrics table of the run (kinematics vs physics rows)
    _wait(lambda: "physics" in st.panels.metrics.content and "kinematics" in st.panels.metrics.content, 10,
          "the metrics table")
    assert page.get_by_text("physics").first.is_visible()
    with page.expect_download(timeout=60_000) as dl:
        page.get_by_role("button", name="Download NPZ").click()
    path = ARTIFACTS / dl.value.suggested_filename
    dl.value.save_as(path)
    if path.suffix == ".zip":
        import zipfile

        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            z.extractall(ARTIFACTS / "npz")
        npz = [ARTIFACTS / "npz" / n for n in names if n.endswith(".npz")][0]
    else:
        npz = path
    with np.load(npz) as z:
        keys = set(z.files)
        arrays = {k: z[k] for k in keys}
    assert any(a.ndim >= 2 and a.shape[0] == N_FRAMES for a in arrays.values()), keys
    _shot(page, "08_results")


def test_recording_download_is_a_viser_file(studio, page):
    """The .viser recording: 8-byte size + zstd(8-byte msgpack length + msgpack + buffers)."""
    import msgspec
    import zstandard

    st, _ = studio
    _tab(page, "Results")
    with page.expect_download(timeout=120_000) as dl:
        page.get_by_role("button", name="Download recording (.viser)").click()
    data = (ARTIFACTS / "rec.viser")
    dl.value.save_as(data)
    raw = data.read_bytes()
    inner_size = int.from_bytes(raw[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[8:], max_output_size=inner_size)
    n = int.from_bytes(inner[:8], "little")
    meta = msgspec.msgpack.decode(inner[8:8 + n])
    # one sleep of 1/fps per frame of the clip
    assert abs(meta["durationSeconds"] - st.tracks.n_frames / st.ui.fps) < 1e-6
    assert len(meta["messages"]) > st.tracks.n_frames


def test_the_builtin_demo_opens(studio, browser_context):
    """`diffphy-studio` with no arguments: the built-in demo clip (generated on first use)."""
    from app import main
    from diffphy_core import estimates

    p = argparse.ArgumentParser()
    main.add_arguments(p)
    server, st, url = main.start(p.parse_args(["--port", "8481"]), verbose=False)
    try:
        demo_est = estimates.load(st.session.estimates_path)
        assert st.tracks.n_frames == demo_est.n_frames and st.session.video_path.exists()
        st.tick()
        pg = browser_context.new_page()
        _open(pg, url, st)
        st.tick()
        time.sleep(1.0)
        img = _canvas_pixels(_shot(pg, "09_demo"))
        assert img.std() > 5
        pg.close()
    finally:
        server.stop()
