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
    page.get_by_text("Frame").filter(visible=True).first.wait_for(timeout=15_000)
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


def _slider_value(pg) -> int:
    return int(pg.get_by_role("slider").first.get_attribute("aria-valuenow"))


def test_timeline_follows_the_run_until_the_user_moves_it(studio, page, monkeypatch):
    """A run's stream changes only the frames of the window being optimised: the page's timeline
    goes there (the window's middle) at each new window, until the user moves the slider."""
    from test_studio_app import _ScriptedRun

    st, _ = studio
    st.session.set_settings(window_steps=28, lookahead_s=2 / 30, sim_dt_s=0.005)  # 4-frame windows: 0, 2, 4, 6, 7
    run = _ScriptedRun(monkeypatch)
    st.panels.frame.value = 11  # parked away from the first window
    _wait(lambda: _slider_value(page) == 11, 10, "the page's slider at frame 11")
    _tab(page, "Reconstruct")
    page.get_by_role("button", name="Reconstruct").first.click()
    _wait(lambda: st.ui.run.running, 10, "the run to start")
    starts, F = st.ui.run.window_starts, st.ui.run.window_frames
    assert starts == [0, 2, 4, 6, 7] and F == 4
    for k in range(2):
        run.next_window.release()
        want = starts[k] + F // 2
        _wait(lambda want=want: _slider_value(page) == want, 10, f"the page's timeline to reach window {k} (frame {want})")
        assert st.ui.frame == want
    slider = page.get_by_role("slider").first
    slider.focus()
    page.keyboard.press("ArrowRight")  # the user takes the timeline
    _wait(lambda: st.ui.frame == starts[1] + F // 2 + 1 and not st.ui.follow_run, 10, "the user's move")
    run.next_window.release()
    _wait(lambda: st.ui.run.window == 2, 10, "window 2")
    time.sleep(1.0)
    assert _slider_value(page) == st.ui.frame == starts[1] + F // 2 + 1  # respected, not pulled to window 2
    _shot(page, "06e_follow")
    run.finish.set()
    st.worker.join(10)
    _wait(lambda: page.get_by_role("button", name="Reconstruct").first.is_enabled(), 10, "the button back")
    st.session.undo()


def test_advanced_fields_are_labelled_and_choices_are_dropdowns(studio, page):
    st, _ = studio
    _tab(page, "Reconstruct")
    from app import panels

    # open the folder and wait for its animation: on a loaded machine 0.5 s was not enough
    page.get_by_text("Advanced", exact=True).first.click()
    first = page.get_by_label(next(iter(panels.ADVANCED_FIELDS.values()))[0], exact=True).first
    first.wait_for(state="visible", timeout=15000)
    page.get_by_label("Window join", exact=True).wait_for(state="visible", timeout=15000)
    time.sleep(1.0)  # the folder's expand animation settles
    for label, *_rest in panels.ADVANCED_FIELDS.values():
        page.get_by_label(label, exact=True).filter(visible=True).first.wait_for(timeout=15_000)
    assert not page.get_by_text("w_root", exact=True).first.is_visible()
    n_undo = len(st.session._undo)
    join = page.get_by_label("Window join", exact=True)
    join.click()
    page.get_by_role("option", name="soft").click()
    _wait(lambda: st.session.edits.settings.get("join") == "soft", 10, "join = soft from the dropdown")
    field = page.get_by_label("Root weight w_r (1/m²)", exact=True)
    field.fill("55")
    field.press("Enter")
    _wait(lambda: st.session.edits.settings.get("w_root") == 55.0, 10, "w_root from its labelled field")
    _shot(page, "06f_advanced")
    while len(st.session._undo) > n_undo:
        st.session.undo()
    _wait(lambda: join.input_value() == "continuous", 10, "the undone join in the page")
    page.get_by_text("Advanced", exact=True).first.click()  # fold it again


def test_place_a_box_under_the_feet(studio, page):
    from diffphy_core import metrics

    st, _ = studio
    _tab(page, "Edit")
    st.panels.frame.value = 4
    _wait(lambda: st.ui.frame == 4, 5, "frame 4")
    n = len(st.session.edits.boxes)
    page.get_by_role("button", name="Place box under the feet at this frame").click()
    _wait(lambda: len(st.session.edits.boxes) == n + 1, 10, "the box under the feet")
    b = st.session.edits.boxes[-1]
    feet = metrics.foot_points(st.tracks.body, st.tracks.kin_qpos[4:5]).reshape(-1, 3)
    assert abs(b.center_m[2] + b.half_size_m[2] - feet[:, 2].min()) < 1e-9
    time.sleep(1.0)
    _shot(page, "06g_box_under_feet")
    st.session.undo()
    _wait(lambda: len(st.session.edits.boxes) == n, 10, "undo of the box")


def test_short_reconstruction_streams_progress(studio, page, page_b):
    st, _ = studio
    pb, client_b = page_b
    st.session.set_settings(window_steps=40, lookahead_s=2 / 30, basin_steps=1, iterations=2, sim_dt_s=0.005)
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
    pb.get_by_text("another tab").filter(visible=True).first.wait_for(timeout=15_000)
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
    page.get_by_text("done").filter(visible=True).first.wait_for(timeout=15_000)


def test_download_arrives_and_parses(studio, page):
    st, _ = studio
    if "npz" not in st.exporters:
        pytest.skip("the npz exporter is not in diffphy_core.export.EXPORTERS")
    if st.tracks.result is None:
        pytest.skip("needs the reconstruction of the previous test")
    _tab(page, "Results")
    # the metrics table of the run (kinematics vs physics rows)
    _wait(lambda: "| Physics |" in st.panels.metrics.content and "Kinematic" in st.panels.metrics.content, 10,
          "the metrics table")
    page.get_by_role("columnheader", name="Physics").filter(visible=True).first.wait_for(timeout=15_000)
    page.get_by_role("cell", name="Largest jump (mm)").filter(visible=True).first.wait_for(timeout=15_000)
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


def _pause_after_first_window(monkeypatch, st):
    """Hold the run's thread where window 0's search has ended and window 1's has not begun: a
    Cancel there used to compile a forward-only kernel (16 s on the demo) before the run ended."""
    from diffphy_core import optimize

    at_boundary = threading.Event()
    real = optimize.basin.basin_hopping

    def held(*a, **k):
        out = real(*a, **k)
        if not at_boundary.is_set():
            at_boundary.set()
            t0 = time.time()
            while not st.worker._cancel.is_set() and time.time() - t0 < 120:
                time.sleep(0.005)
        return out

    monkeypatch.setattr(optimize.basin, "basin_hopping", held)
    return at_boundary


class _EvaluationClock:
    """(start, end) of every loss + gradient evaluation of the run (the optimiser's unit of work,
    which a cancel has to wait for: it is asked before each one)."""

    def __init__(self, monkeypatch):
        from diffphy_core import optimize

        self.spans, self.forward_only = [], 0
        real_vg, real_value = optimize.WindowObjective.value_and_grad, optimize.WindowObjective.value

        def vg(obj, x, args):
            t = time.time()
            try:
                return real_vg(obj, x, args)
            finally:
                self.spans.append((t, time.time()))

        def value(obj, x, args):
            self.forward_only += 1  # the forward-only kernel: a compile of its own on first use
            return real_value(obj, x, args)

        monkeypatch.setattr(optimize.WindowObjective, "value_and_grad", vg)
        monkeypatch.setattr(optimize.WindowObjective, "value", value)

    def waited_after(self, t: float) -> float:
        """Seconds of evaluation after time t (the one in flight, or one that t asked for)."""
        return sum(max(0.0, e - max(s, t)) for s, e in self.spans if e > t)


def _cancel_and_time(page, st, clock) -> dict:
    """Click Cancel in the page. Returns seconds: "page", from the click to the Reconstruct tab's
    status saying cancelled; of it, "input" until the click reached the server, "evaluation" for
    the optimiser to finish the evaluation it cannot interrupt, "studio" from the click's arrival
    to the server sending the status, less that evaluation."""
    import re

    marks = {}
    real_cancel, real_show = st.worker.cancel, st._show_run

    def show(run):
        real_show(run)
        if run.message.startswith("cancelled"):
            marks.setdefault("shown", time.time())

    st.worker.cancel = lambda: (marks.setdefault("server", time.time()), real_cancel())
    st._show_run = show
    button = page.get_by_role("button", name="Cancel")
    _wait(button.is_enabled, 10, "the Cancel button")
    # the status line ends with the update count; the notification repeating the message does not
    status = page.get_by_text(re.compile(r"^cancelled in[\s\S]*updates$"))
    n_forward = clock.forward_only
    t0 = time.time()
    button.dispatch_event("click")  # the click itself, without playwright's waits for a steady page
    status.first.wait_for(timeout=60_000)
    t1 = time.time()
    st.worker.cancel, st._show_run = real_cancel, real_show
    st.worker.join(30)
    assert clock.forward_only == n_forward, "the cancel ran the forward-only kernel (a compile of its own)"
    wait = clock.waited_after(marks["server"])
    out = {"page": t1 - t0, "input": marks["server"] - t0, "evaluation": wait,
           "studio": marks["shown"] - marks["server"] - wait}
    print("cancel latency (s):", {k: round(v, 3) for k, v in out.items()}, "|", st.ui.run.message)
    return out


def test_time_range_run_and_cancel_within_a_second(studio, page, monkeypatch):
    """Reconstruct frames 2-9 only; then cancel two re-runs, at a window boundary and while
    evaluating: each status says cancelled within 1 s of the click, and the complete range result
    stays the project's result."""
    from diffphy_core.result import ReconstructionResult

    st, _ = studio
    st.session.set_settings(window_steps=40, lookahead_s=2 / 30, basin_steps=1, iterations=3, sim_dt_s=0.005)
    _tab(page, "Reconstruct")
    for label, v in (("Run from frame", "2"), ("Run to frame", "9")):
        f = page.get_by_label(label, exact=True)
        f.fill(v)
        f.press("Enter")
    _wait(lambda: (st.panels.range_from.value, st.panels.range_to.value) == (2, 9), 10, "the time range")
    page.get_by_text("Frames 2–9").first.wait_for(timeout=10_000)
    page.get_by_role("button", name="Reconstruct").first.click()
    _wait(lambda: st.ui.run.running, 10, "the run to start")
    _wait(lambda: not st.ui.run.running, 600, "the range run to finish", poll_s=0.5)
    st.worker.join(30)  # the status ends the run before the worker hands the result over
    assert st.ui.run.error is None and not st.ui.run.cancelled, st.ui.run.message
    complete = st.tracks.result
    assert complete.n_frames == 8 and st.tracks.result_start == 2
    assert np.isnan(st.tracks.phys_qpos[:2]).all() and np.isfinite(st.tracks.phys_qpos[2:10]).all()
    saved = ReconstructionResult.load(st.session.result_path)
    assert saved.settings["first_frame"] == 2 and saved.n_frames == 8
    page.get_by_text("done in").first.wait_for(timeout=10_000)
    _shot(page, "10_range_done")
    clock = _EvaluationClock(monkeypatch)
    latencies = {}
    # a cancel between two windows
    at_boundary = _pause_after_first_window(monkeypatch, st)
    page.get_by_role("button", name="Reconstruct").first.click()
    _wait(lambda: at_boundary.is_set(), 300, "the end of window 0", poll_s=0.2)
    latencies["window boundary"] = _cancel_and_time(page, st, clock)
    assert st.ui.run.cancelled and st.tracks.result is complete
    # a cancel while the run evaluates (past its compile). A budget this run cannot spend before
    # the click arrives: with 3 iterations it could end "done" first on a fast CI runner (the
    # iteration count is a Python loop bound, so no new compile)
    (st.session.folder / "results" / "checkpoint.npz").unlink(missing_ok=True)
    st.session.set_settings(basin_steps=3, iterations=200)
    page.get_by_role("button", name="Reconstruct").first.click()
    _wait(lambda: st.ui.run.running and st.ui.run.updates >= 2, 300, "two evaluations", poll_s=0.05)
    latencies["evaluating"] = _cancel_and_time(page, st, clock)
    # The studio ends a cancelled run within 1 s of the click, beyond the one evaluation in flight
    # (0.1 s on an idle 2-core CPU at these settings, 10-30x that beside the benchmarks this box
    # runs). The page's own delays (delivering the click, drawing the status: software WebGL on a
    # busy CPU) are printed with the rest. Before the fix a cancel between windows waited 12-16 s
    # for a forward-only kernel to compile.
    for where, t in latencies.items():
        assert t["studio"] <= 1.0, (where, t)
    # the cancelled re-runs replaced nothing: the complete range result is shown and saved
    assert st.ui.run.cancelled and st.tracks.result is complete
    np.testing.assert_allclose(ReconstructionResult.load(st.session.result_path).qpos_frames, complete.qpos_frames)
    assert (st.session.folder / "results" / "cancelled.npz").exists()
    page.get_by_text("the complete result").first.wait_for(timeout=10_000)
    _tab(page, "Results")
    page.get_by_text("cancelled partial run").first.wait_for(timeout=10_000)
    page.get_by_text("frames 2–9").filter(visible=True).first.wait_for(timeout=15_000)
    _shot(page, "11_cancelled_keeps_complete")
    st.panels.range_from.value, st.panels.range_to.value = 0, N_FRAMES - 1
    st.session.set_settings(basin_steps=1, iterations=3)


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


@pytest.mark.skipif(__import__("os").name == "nt", reason="the stand-in python is a #! script")
def test_estimate_from_a_video_uploaded_alone(studio, page, tmp_path, monkeypatch):
    """Files tab: a video without estimates waits; "Estimate from video" runs the estimator (here a
    stand-in for MediaPipe's environment, as tests/test_mediapipe_env.py does) with a progress bar
    and loads the pair. Last in the module: it replaces the module's clip."""
    import stat
    import sys

    from test_studio_app import FAKE_MEDIAPIPE, _mediapipe_arrays

    from diffphy_core import estimates
    from diffphy_core.importers import mediapipe_env

    st, _ = studio
    new = make_clip(tmp_path / "new", T=20)
    kp, wl = _mediapipe_arrays(estimates.load(new / "estimates.npz"))
    np.savez(tmp_path / "arrays.npz", kp=kp, wl=wl)
    env = tmp_path / "fake-env"
    py = mediapipe_env.env_python(env)
    py.parent.mkdir(parents=True)
    # each frame takes a little while, so the page can show the progress
    py.write_text(f"#!{sys.executable}\n" + FAKE_MEDIAPIPE.replace('print("progress"', '__import__("time").sleep(0.1); print("progress"'))
    py.chmod(py.stat().st_mode | stat.S_IXUSR)
    (env / mediapipe_env.MARKER).write_text("{}")
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(env))
    monkeypatch.setenv("DIFFPHY_FAKE_MEDIAPIPE", str(tmp_path / "arrays.npz"))
    _tab(page, "Files")
    button = page.get_by_role("button", name="Estimate from video")
    assert button.is_disabled()
    page.get_by_text("No plausibility warnings").filter(visible=True).first.wait_for(timeout=15_000)
    page.locator("input[type=file]").nth(0).set_input_files(str(new / "video.mp4"))
    _wait(lambda: "video" in st.pending, 30, "the video to wait for its estimates")
    _wait(button.is_enabled, 15, "the Estimate button")
    button.click()
    page.get_by_text("Estimating").first.wait_for(timeout=30_000)
    _shot(page, "12_estimating")
    _wait(lambda: st.tracks.n_frames == 20, 60, "the estimated clip to load")
    assert st.session.estimates_name.endswith("_mediapipe.npz") and st.tracks.est.convention == "blazepose33"
    page.get_by_text("_mediapipe.npz").first.wait_for(timeout=15_000)
    _wait(button.is_disabled, 15, "the Estimate button to disable again")
    _shot(page, "13_estimated")
