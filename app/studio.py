"""The studio controller: wires the GUI to the Session, the worker and the scene.

GUI callbacks (viser's thread pool) only record edits in the Session or set flags in UiState;
`tick`, called by the main loop, redraws whatever the flags say changed.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import viser
from scipy.spatial.transform import Rotation

from diffphy_core import estimates as estimates_mod
from diffphy_core import optimize, quat
from diffphy_core.errors import DiffPhyError, InputError
from diffphy_core.scene import Box, Scene
from diffphy_core.session import Session

from . import core, exports, panels, recording, uploads
from .frames import FrameSource, draw_bad_banner, draw_points
from .state import Tracks, UiState
from .view import SceneView
from .worker import EstimateWorker, ReconstructWorker, RunRequest

KEYPOINT_RGB = (40, 220, 90)
REPROJECTED_RGB = (255, 140, 40)
STREAM_HZ_DURING_RUN = 12.0  # frames per second the view sends while a reconstruction runs (target >= 10)
ALREADY_RUNNING = "a reconstruction is already running (started here or in another tab); wait for it or cancel it first."
ESTIMATING = "the poses of the uploaded video are being estimated; the clip changes when that finishes."
#: where a cancelled run goes when the project has a complete result, which it must not replace
PARTIAL_RESULT = "results/cancelled.npz"


class Studio:
    def __init__(self, server: viser.ViserServer, session: Session, max_upload_bytes: int = 500_000_000,
                 tracks: Tracks | None = None):
        self.server = server
        self.session = session
        self.max_upload_bytes = int(max_upload_bytes)
        self.ui = UiState()
        self.exporters = exports.available_exporters()
        self.tracks: Tracks = tracks if tracks is not None else core.build_tracks(session)
        self.ui.fps = float(self.tracks.est.fps)
        self.frames = FrameSource(session.video_path, self.tracks.est.image_size)
        self.view = SceneView(server)
        self.panels = panels.build(server, self.tracks.n_frames, self.ui.fps, self.frames.frame(0), self.exporters)
        self.worker = ReconstructWorker(self.ui.run, self.ui.lock, self._on_best, self._on_done)
        self.estimator = EstimateWorker(self._on_estimate_progress, self._on_estimate_done)
        self._estimate_progress: tuple[int, int] | None = None  # (frames done, total) while estimating
        #: uploads that fit no partner yet, by kind ("video", "estimates"): loaded once their pair arrives
        self.pending: dict[str, uploads.PendingInput] = {}
        self._last_advance = time.time()
        self._last_shown = 0.0
        self._run_shown = -1
        self._msg_shown = None
        self._metrics_text = None
        self._followed = None  # (run, window) the timeline last jumped to
        self._runs = 0
        if self.tracks.result is not None:
            self.ui.run.message = loaded_message(self.tracks.result, self.session.result_path)
            self.ui.run.cancelled = is_partial(self.tracks.result)
        self._wire()
        self._aim_initial_camera()
        self.view.on_box_gizmo = self._guarded_gizmo(self.on_box_gizmo)
        self.view.on_ground_gizmo = self._guarded_gizmo(self.on_ground_gizmo)
        session.listeners.append(self._on_session_change)
        self._rebuild_all()

    # ------------------------------------------------------------ helpers
    def notify(self, client, title: str, body: str, color: str = "blue") -> None:
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            c.add_notification(title, body, color=color, auto_close_seconds=8.0)

    def _guard(self, fn):
        """Run a callback; user errors become a red notification and change nothing."""
        def cb(ev):
            try:
                fn(ev)
            except DiffPhyError as e:
                self.notify(ev.client, "Not applied", str(e), "red")
        return cb

    def _aim_initial_camera(self) -> None:
        """Browsers open looking at the person from the front-left, 4 m away, from above the hips."""
        root = np.asarray(self.tracks.kin_qpos[0, :3])
        cam = np.asarray(self.tracks.world_from_camera)[:3, 3]
        away = root[:2] - cam[:2]
        away = away / max(np.linalg.norm(away), 1e-6)
        side = np.array([-away[1], away[0]])
        eye = root[:2] - 2.8 * away + 2.8 * side
        self.server.initial_camera.position = (float(eye[0]), float(eye[1]), float(root[2]) + 1.2)
        self.server.initial_camera.look_at = (float(root[0]), float(root[1]), float(root[2]) * 0.6)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _guarded_gizmo(self, fn):
        def cb(phase):
            try:
                fn(phase)
            except DiffPhyError as e:
                self.notify(None, "Not applied", str(e), "red")
        return cb

    def _rebuild_all(self) -> None:
        with self.ui.lock:
            self.ui.body_dirty = True
            self.ui.scene_dirty = self.ui.frame_dirty = self.ui.plots_dirty = True
        self._sync_fields()

    # ------------------------------------------------------------ wiring
    def _wire(self) -> None:
        p, ui, s = self.panels, self.ui, self.session

        @p.frame.on_update
        def _(ev):
            ui.frame = int(p.frame.value)
            ui.frame_dirty = True
            if ev.client is not None:  # the user's own move (programmatic sets have no client)
                ui.follow_run = False

        @p.play.on_update
        def _(ev):
            ui.playing = bool(p.play.value)
            self._last_advance = time.time()
            if ev.client is not None:
                ui.follow_run = False

        @p.fps.on_update
        def _(ev):
            ui.fps = float(p.fps.value)

        for name in ("show_kin", "show_phys", "show_keypoints", "side_by_side"):
            def make(n):
                def cb(ev):
                    setattr(ui, n, bool(getattr(p, n).value))
                    ui.frame_dirty = ui.scene_dirty = True
                return cb
            getattr(p, name).on_update(make(name))

        p.undo.on_click(self._guard(lambda ev: s.undo() or self.notify(ev.client, "Undo", "nothing to undo")))
        p.redo.on_click(self._guard(lambda ev: s.redo() or self.notify(ev.client, "Redo", "nothing to redo")))
        self.server.gui.add_command("Mark frame bad", hotkey="B").on_trigger(
            lambda ev: s.set_bad_frames(ui.frame, ui.frame))
        self.server.gui.add_command("Undo", hotkey="Z", modifier="cmd/ctrl").on_trigger(lambda ev: s.undo())
        self.server.gui.add_command("Redo", hotkey="Y", modifier="cmd/ctrl").on_trigger(lambda ev: s.redo())

        # ground
        p.ground_estimate.on_click(self._guard(self._estimate_ground))

        @p.ground_gizmo.on_update
        def _(ev):
            self.view.ground_gizmo.visible = bool(p.ground_gizmo.value)

        def ground_fields(ev):
            if ev.client is None:
                return
            T = np.eye(4)
            T[:3, :3] = Rotation.from_euler("xyz", p.ground_rot_deg.value, degrees=True).as_matrix()
            T[:3, 3] = p.ground_pos.value
            s.set_ground(T)

        p.ground_pos.on_update(self._guard(ground_fields))
        p.ground_rot_deg.on_update(self._guard(ground_fields))

        # boxes
        p.box_add.on_click(self._guard(self._add_box))
        p.box_under_feet.on_click(self._guard(self._box_under_feet))
        p.box_delete.on_click(self._guard(lambda ev: self._selected() is not None and s.delete_box(self._selected())))

        @p.box_select.on_update
        def _(ev):
            ui.selected_box = self._selected()
            ui.scene_dirty = True
            self._sync_fields()

        def box_fields(ev):
            i = self._selected()
            if ev.client is None or i is None:
                return
            b = s.edits.boxes[i]
            s.update_box(i, dataclasses.replace(b, center_m=tuple(map(float, p.box_center.value)),
                                                half_size_m=tuple(float(v) / 2.0 for v in p.box_size.value)))

        p.box_center.on_update(self._guard(box_fields))
        p.box_size.on_update(self._guard(box_fields))

        # bad frames
        p.bad_mark.on_click(self._guard(lambda ev: s.set_bad_frames(ui.frame, ui.frame, True)))
        p.bad_clear.on_click(self._guard(lambda ev: s.set_bad_frames(ui.frame, ui.frame, False)))
        p.bad_mark_range.on_click(self._guard(lambda ev: s.set_bad_frames(int(p.bad_from.value), int(p.bad_to.value), True)))
        p.bad_clear_range.on_click(self._guard(lambda ev: s.set_bad_frames(int(p.bad_from.value), int(p.bad_to.value), False)))

        # body
        def body_fields(ev):
            if ev.client is not None:
                s.set_body(float(p.height.value), float(p.mass.value))

        p.height.on_update(self._guard(body_fields))
        p.mass.on_update(self._guard(body_fields))

        # reconstruct
        p.run.on_click(self._guard(self._start_run))
        p.cancel.on_click(lambda ev: self.worker.cancel())
        p.range_from.on_update(lambda ev: self._show_range())
        p.range_to.on_update(lambda ev: self._show_range())
        defaults = optimize.PRESETS[optimize.DEFAULT_PRESET]
        for name, h in p.advanced.items():
            def make_adv(n, handle):
                kind = type(getattr(defaults, n))  # int fields stay ints

                def cb(ev):
                    if ev.client is not None:
                        s.set_settings(**{n: kind(handle.value)})
                return cb
            h.on_update(self._guard(make_adv(name, h)))

        # results
        for fmt, btn in p.exports.items():
            btn.on_click(self._guard(lambda ev, f=fmt: self._export(ev.client, f)))
        p.record.on_click(self._guard(lambda ev: self._record(ev.client)))

        # files
        p.upload_video.on_upload(self._guard(lambda ev: self._upload(ev.client, p.upload_video.value, "video")))
        p.upload_estimates.on_upload(self._guard(lambda ev: self._upload(ev.client, p.upload_estimates.value, "estimates")))
        p.estimate_video.on_click(self._guard(self._start_estimate))

    def _selected(self) -> int | None:
        v = self.panels.box_select.value
        names = [f"{i}: {b.name}" for i, b in enumerate(self.session.edits.boxes)]
        return names.index(v) if v in names else None

    # ------------------------------------------------------------ session -> view
    def _on_session_change(self, label: str) -> None:
        """Called after every edit (any thread): bring the tracks in line with the edits."""
        e = self.session.edits
        if core.placement_of(self.session) != self.tracks.placement:
            # the kinematic track itself moves: prepare it again (seconds, so outside the lock)
            new = core.build_tracks(self.session)
            with self.ui.lock:
                self.tracks = new
                self.ui.body_dirty = True
        with self.ui.lock:
            tr = self.tracks
            want = tr.estimated_world_from_camera if e.world_from_camera is None else np.asarray(e.world_from_camera)
            if not np.allclose(want, tr.world_from_camera):
                tr = core.rebase(tr, want)
            shape = core.body_for(self.session, tr.est)
            if not (np.isclose(shape.height_m, tr.body.height_m) and np.isclose(shape.mass_kg, tr.body.mass_kg)):
                tr = dataclasses.replace(tr, body=shape)
                self.ui.body_dirty = True
            tr = dataclasses.replace(tr, est=self.session.load_estimates()) if "bad frames" in label else tr
            self.tracks = tr
            nb = len(e.boxes)
            if self.ui.selected_box is not None and self.ui.selected_box >= nb:
                self.ui.selected_box = nb - 1 if nb else None
            if label == "add box":
                self.ui.selected_box = nb - 1
            self.ui.scene_dirty = self.ui.frame_dirty = self.ui.plots_dirty = True
        self._sync_fields()

    def _sync_fields(self) -> None:
        """Show the session's values in the edit fields (programmatic sets: client None)."""
        p, e, tr = self.panels, self.session.edits, self.tracks
        T = tr.world_from_camera
        p.ground_pos.value = tuple(np.round(T[:3, 3], 4))
        p.ground_rot_deg.value = tuple(np.round(Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True), 3))
        names = [f"{i}: {b.name}" for i, b in enumerate(e.boxes)]
        p.box_select.options = tuple(names) if names else ("none",)
        sel = self.ui.selected_box
        p.box_select.value = names[sel] if sel is not None and sel < len(names) else (names[-1] if names else "none")
        if sel is not None and sel < len(e.boxes):
            p.box_center.value = tuple(e.boxes[sel].center_m)
            p.box_size.value = tuple(2.0 * np.asarray(e.boxes[sel].half_size_m))
        p.height.value = round(float(tr.body.height_m), 3)
        p.mass.value = round(float(tr.body.mass_kg), 2)
        defaults = optimize.PRESETS[optimize.DEFAULT_PRESET]
        for name, h in p.advanced.items():
            h.value = e.settings.get(name, getattr(defaults, name))
        p.bad_info.content = f"**Bad frames:** {panels.frame_ranges(e.bad_frames)}"
        p.undo.disabled = not self.session.can_undo
        p.redo.disabled = not self.session.can_redo
        vn = self.session.video_name or "none (keypoints on grey)"
        waiting = "".join(f"**Waiting:** {k} `{w.name}` ({w.n_frames} frames) for its "
                          f"{'estimates' if k == 'video' else 'video'}  \n" for k, w in sorted(self.pending.items()))
        est_state = ""
        if self._estimate_progress is not None:
            done, total = self._estimate_progress
            est_state = f"**Estimating** the poses of `{self.pending['video'].name if 'video' in self.pending else 'the video'}`: {done}/{total} frames  \n"
        ref = f"  \n**Ground truth:** `{self.session.reference_name}`" if tr.reference is not None else ""
        p.files_info.content = (f"**Project:** `{self.session.folder}`  \n**Video:** `{vn}`  \n"
                                f"**Estimates:** `{self.session.estimates_name}`{ref}  \n{waiting}{est_state}"
                                f"Upload limit {self.max_upload_bytes / 1e6:.0f} MB."
                                + ("  \nA video uploaded alone can be estimated here: **Estimate from video**."
                                   if "video" in self.pending and self._estimate_progress is None else ""))
        p.estimate_video.disabled = "video" not in self.pending or self.estimator.running
        p.warnings.content = panels.warnings_markdown(tr.warnings)
        p.results_info.content = self._results_info()
        self._show_range()

    # ------------------------------------------------------------ edits needing the core
    def _estimate_ground(self, ev) -> None:
        from diffphy_core import pipeline

        self.notify(ev.client, "Ground", "estimating the ground plane from the kinematic track…")
        setup = pipeline.prepare(self.session.load_estimates(), scene=None, body=self.tracks.body,
                                 placement=core.placement_of(self.session), video=self.session.video_path)
        with self.ui.lock:
            self.tracks = dataclasses.replace(self.tracks, estimated_world_from_camera=np.asarray(setup.scene.world_from_camera))
        self.session.set_ground(setup.scene.world_from_camera)
        self.notify(ev.client, "Ground", f"ground estimated: {pipeline.ground_line(setup)}")

    def _box_under_feet(self, ev) -> None:
        tr = self.tracks
        t = int(np.clip(self.ui.frame, 0, tr.n_frames - 1))
        self.session.add_box(core.box_under_feet(tr.body, tr.kin_qpos[t], f"box{len(self.session.edits.boxes) + 1}"))

    def _add_box(self, ev) -> None:
        tr = self.tracks
        root = tr.kin_qpos[int(np.clip(self.ui.frame, 0, tr.n_frames - 1)), :3]
        n = len(self.session.edits.boxes)
        half = (0.2, 0.2, 0.2)
        # resting on the ground (world z = 0), beside the person: a box in the air is never what was meant
        self.session.add_box(Box(center_m=(float(root[0]) + 0.6, float(root[1]), half[2]), half_size_m=half,
                                 name=f"box{n + 1}"))

    def on_box_gizmo(self, phase: str) -> None:
        """Gizmo drag: move the box live; record one undoable edit when the drag ends."""
        i = self.ui.selected_box
        g = self.view.box_gizmo
        if i is None or g is None or i >= len(self.session.edits.boxes):
            return
        b = dataclasses.replace(self.session.edits.boxes[i], center_m=tuple(map(float, g.position)),
                                quat_wxyz=tuple(map(float, quat.normalize(np.asarray(g.wxyz)))))
        if phase == "end":
            self.session.update_box(i, b)
        else:
            self.view.move_box(i, b)

    def on_ground_gizmo(self, phase: str) -> None:
        g = self.view.ground_gizmo
        if phase != "end":
            return
        T = np.eye(4)
        T[:3, :3] = quat.to_matrix(quat.normalize(np.asarray(g.wxyz, np.float64)))
        T[:3, 3] = g.position
        self.session.set_ground(T)

    # ------------------------------------------------------------ reconstruction
    def _start_run(self, ev) -> None:
        """The Reconstruct button, from any tab: one run at a time, a second press is refused."""
        if self.worker.running:
            self.notify(ev.client, "Already running", ALREADY_RUNNING, "yellow")
            return
        if self.estimator.running:
            self.notify(ev.client, "Estimating", ESTIMATING, "yellow")
            return
        req = self.run_request()
        ckpt = self.session.folder / "results" / "checkpoint.npz"
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        # a run killed with the studio goes on from its last finished window when restarted unedited
        req.checkpoint = ckpt
        with self.ui.lock:
            # the timeline follows the window being optimised until the user moves it
            self.ui.follow_run = not self.ui.playing
            if not self.worker.start(req):  # another tab's press got there between the check and here
                self.notify(ev.client, "Already running", ALREADY_RUNNING, "yellow")
                return
            self._runs += 1
        self.panels.cancel.disabled = False
        self.panels.run.disabled = True

    def run_range(self) -> tuple[int, int]:
        """(first, last) clip frames of the Reconstruct tab's time range, inclusive, at least 2 frames."""
        n = self.tracks.n_frames
        a, b = sorted((int(self.panels.range_from.value), int(self.panels.range_to.value)))
        a, b = max(0, a), min(n - 1, b)
        if b - a < 1:
            raise InputError(None, f"the time range {a}–{b} has fewer than 2 frames.",
                             "set 'Run to frame' at least one frame after 'Run from frame'.", "time range")
        return a, b

    def run_request(self, checkpoint=None) -> RunRequest:
        """What a press of Reconstruct runs: the project's estimates over the time range (cut like
        `diffphy reconstruct --seconds` does), ground, boxes, body and settings."""
        tr = self.tracks
        a, b = self.run_range()
        scene = Scene(world_from_camera=tr.world_from_camera, boxes=list(self.session.edits.boxes))
        est = self.session.load_estimates()
        if (a, b) != (0, tr.n_frames - 1):
            est = est.slice(a, b + 1)
        return RunRequest(est=est, scene=scene, body=tr.body, settings=dict(self.session.edits.settings),
                          checkpoint=checkpoint, first_frame=a)

    def _on_best(self, qpos: np.ndarray) -> None:
        with self.ui.lock:
            tr = self.tracks
            start = self.ui.run.first_frame
            if qpos.shape[1:] != tr.kin_qpos.shape[1:] or start + qpos.shape[0] > tr.n_frames:
                return
            self.tracks = core.with_physics(tr, qpos, core.landmarks_of(tr.body, qpos), start=start)
            self.ui.frame_dirty = True

    def _on_done(self, result, error) -> None:
        """Worker thread, after a run: keep the result, and whatever happens let the user run again.

        A cancelled run never replaces a complete result: it goes to PARTIAL_RESULT and the view
        goes back to the complete one; without a complete result the partial is the result."""
        try:
            if result is not None and hasattr(result, "settings"):
                result.settings["first_frame"] = int(self.ui.run.first_frame)
                prev = self.tracks.result
                if self.ui.run.cancelled and prev is not None and not is_partial(prev):
                    saved = self._save_partial(result)
                    with self.ui.lock:
                        self.tracks = core.with_result(self.tracks, prev)
                        self.ui.run.message += (f"; the complete result ({describe(prev, self.session.result_path)}) stays"
                                                + (f", the partial run is in `{PARTIAL_RESULT}`" if saved else ""))
                else:
                    saved = self._save_result(result)
                    if saved and not self.ui.run.cancelled:
                        (self.session.folder / PARTIAL_RESULT).unlink(missing_ok=True)  # superseded
                    with self.ui.lock:
                        self.tracks = core.with_result(self.tracks, result)
                with self.ui.lock:
                    self.ui.frame_dirty = self.ui.plots_dirty = self.ui.scene_dirty = True
                if saved:
                    self.notify(None, "Reconstruction", self.ui.run.message, "yellow" if self.ui.run.cancelled else "green")
            elif error:
                self.notify(None, "Reconstruction failed", error, "red")
            elif self.ui.run.cancelled and self.tracks.result is not None:  # nothing new: show the kept result again
                with self.ui.lock:
                    self.tracks = core.with_result(self.tracks, self.tracks.result)
        finally:
            with self.ui.lock:
                self.ui.follow_run = False
            self.panels.cancel.disabled = True
            self.panels.run.disabled = False
            self.panels.results_info.content = self._results_info()

    def _save_result(self, result) -> bool:
        """Write the result into the project; a failed write (disk full, read-only folder) keeps
        the previous result file and says so instead of killing the worker thread."""
        try:
            self.session.set_result(result)
            return True
        except (OSError, ValueError, DiffPhyError) as e:
            self.notify(None, "Result not saved", f"{e} It is shown, but the project keeps its "
                        "previous result: free some space (or fix the folder's permissions) and run again.", "red")
            with self.ui.lock:
                self.ui.run.message = "done, but the result could not be saved: " + str(e)
            return False

    def _save_partial(self, result) -> bool:
        path = self.session.folder / PARTIAL_RESULT
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            result.save(path)
            return True
        except (OSError, ValueError, DiffPhyError) as e:
            self.notify(None, "Partial result not saved", str(e), "yellow")
            return False

    def _results_info(self) -> str:
        """What the Results tab shows: which result, over which frames, and any cancelled partial."""
        tr = self.tracks
        n = len(tr.warnings)
        lines = []
        if tr.result is None:
            lines.append("No result yet: press Reconstruct (Reconstruct tab).")
        else:
            kind = "a cancelled run (no complete run yet)" if is_partial(tr.result) else "the last complete run"
            lines.append(f"**Shown:** {kind}, {describe(tr.result, self.session.result_path)}.")
            if tr.result.n_frames < tr.n_frames:
                lines.append("Outside its range the clip has the kinematic body only.")
        partial = self.session.folder / PARTIAL_RESULT
        if partial.exists() and tr.result is not None and not is_partial(tr.result):
            lines.append(f"A cancelled partial run of {_when(partial)} exists: `{PARTIAL_RESULT}` (not shown; the next "
                         "complete run removes it).")
        if n:
            lines.append(f"The clip has {n} plausibility warning{'s' if n > 1 else ''} (Files tab).")
        return "  \n".join(lines)

    def _show_range(self) -> None:
        p, n, fps = self.panels, self.tracks.n_frames, self.tracks.est.fps
        a, b = sorted((int(p.range_from.value), int(p.range_to.value)))
        if b - a < 1:
            p.range_info.content = "**The range needs at least 2 frames.**"
        elif (a, b) == (0, n - 1):
            p.range_info.content = f"Whole clip: frames 0–{n - 1} ({n / fps:.2f} s)."
        else:
            p.range_info.content = (f"Frames {a}–{b} ({a / fps:.2f}–{b / fps:.2f} s, {b - a + 1} frames); "
                                    "the rest of the clip stays kinematic.")

    # ------------------------------------------------------------ estimate from video
    def _start_estimate(self, ev) -> None:
        vid = self.pending.get("video")
        if vid is None:
            raise InputError(None, "there is no video waiting for estimates.",
                             "upload a video first (Files tab, Upload video).")
        if self.worker.running:
            self.notify(ev.client, "Reconstruction running", "the clip cannot change while a reconstruction runs: "
                        "wait for it or cancel it, then estimate.", "yellow")
            return
        self._estimate_progress = (0, vid.n_frames)
        if not self.estimator.start(vid.path):
            self.notify(ev.client, "Already estimating", ESTIMATING, "yellow")
            return
        self.panels.estimate_progress.value = 0.0
        self.panels.estimate_progress.visible = True
        self.notify(ev.client, "Estimating", f"MediaPipe Pose on `{vid.name}` ({vid.n_frames} frames); the first use "
                    "installs MediaPipe's own environment (about 250 MB, once).")
        self._sync_fields()

    def _on_estimate_progress(self, done: int, total: int) -> None:
        last = self._estimate_progress
        self._estimate_progress = (int(done), int(total))
        # a long video reports thousands of frames: the page hears of every percent, not each frame
        if last is None or int(100 * done / max(total, 1)) != int(100 * last[0] / max(last[1], 1)) or done == total:
            self.panels.estimate_progress.value = float(100.0 * done / max(total, 1))
            self._sync_fields()

    def _on_estimate_done(self, est, error) -> None:
        """Estimator thread: load the video with its new estimates (or say why not)."""
        vid = self.pending.get("video")
        self._estimate_progress = None
        self.panels.estimate_progress.visible = False
        try:
            if error or est is None:
                self.notify(None, "Estimate failed", error or "no estimates came back.", "red")
                return
            out = vid.path.with_name(vid.path.stem + "_mediapipe.npz")
            estimates_mod.save(est, out)
            self._replace_inputs(None, video_path=vid.path, estimates_path=out)
            self.pending.pop("video", None)
            self.pending.pop("estimates", None)
        except DiffPhyError as e:
            self.notify(None, "Estimates not loaded", str(e), "red")
        finally:
            self._sync_fields()

    # ------------------------------------------------------------ export / record / upload
    def _export(self, client, fmt: str) -> None:
        name, data = exports.export_download(self.tracks.result, fmt, self.exporters, self.session.folder / "exports")
        self._send(client, name, data)

    def _record(self, client) -> None:
        """Play the clip once into a .viser recording (viewable offline with viser's player)."""
        data = recording.record_clip(self.server, self.view, self.ui, lambda: self.tracks)
        self._send(client, recording.FILE_NAME, data)

    def _send(self, client, name: str, data: bytes) -> None:
        """A download to the client that asked (None: the first connected one)."""
        (client or next(iter(self.server.get_clients().values()))).send_file_download(name, data, save_immediately=True)

    def _upload(self, client, upload, kind: str) -> None:
        """An uploaded video or estimates file, either first: each is validated on its own, then
        loaded with the partner it fits (the other upload waiting, else the loaded clip's). One that
        fits neither waits in `self.pending` and the loaded clip stays until a consistent pair exists."""
        if not upload.name:
            return
        item = uploads.read_upload(self.session, upload, kind, self.max_upload_bytes)
        other = uploads.PARTNER[kind]
        pairing = uploads.pair(item, self.pending.get(other), uploads.loaded_input(self.session, self.tracks, other),
                               self.tracks.n_frames)
        if pairing.paths is not None:
            self._replace_inputs(client, **pairing.paths)
            for k in pairing.settled:
                self.pending.pop(k, None)
            self._sync_fields()
            return
        self.pending[kind] = item
        self._sync_fields()
        self.notify(client, pairing.title, pairing.message, "yellow")

    def _replace_inputs(self, client, **paths) -> None:
        """Switch inputs; if the new clip cannot be prepared, go back to the old one untouched."""
        snap = self.session.snapshot()
        self.session.set_inputs(**paths)
        try:
            tr = core.build_tracks(self.session)
        except Exception:
            self.session.restore(snap)
            raise
        self._reload(client, tr)

    def _reload(self, client, tr: Tracks) -> None:
        with self.ui.lock:
            self.tracks = tr
            self.frames.close()
            self.frames = FrameSource(self.session.video_path, tr.est.image_size)
            self.ui.frame = 0
            self.panels.frame.max = max(tr.n_frames - 1, 1)
            self.panels.frame.value = 0
            self.panels.bad_from.max = self.panels.bad_to.max = max(tr.n_frames - 1, 0)
            last = max(tr.n_frames - 1, 1)
            self.panels.range_from.max = self.panels.range_to.max = last
            self.panels.range_from.value, self.panels.range_to.value = 0, last
            self._metrics_text = None
        self._rebuild_all()
        self.notify(client, "Loaded", f"{tr.n_frames} frames at {tr.est.fps:g} fps.", "green")

    # ------------------------------------------------------------ main loop
    def tick(self) -> None:
        ui, p = self.ui, self.panels
        now = time.time()
        # while a run computes, frames go out at most STREAM_HZ_DURING_RUN times a second: each costs
        # the loop (poses, overlay, JPEG) CPU the run needs (`diffphy bench studio --client none`:
        # +20% at the clip's 30 fps on 2 cores); the playback clock itself keeps the clip's fps
        frame_due_later = ui.run.running and now - self._last_shown < 1.0 / STREAM_HZ_DURING_RUN
        if ui.playing and now - self._last_advance >= 1.0 / max(ui.fps, 1.0):
            self._last_advance = now
            ui.frame = (ui.frame + 1) % self.tracks.n_frames
            p.frame.value = ui.frame
            ui.frame_dirty = True
        self._follow_run()
        with ui.lock:
            tr = self.tracks
            scene_dirty, frame_dirty, plots_dirty, body_dirty = ui.scene_dirty, ui.frame_dirty, ui.plots_dirty, ui.body_dirty
            ui.scene_dirty = ui.frame_dirty = ui.plots_dirty = ui.body_dirty = False
            run = dataclasses.replace(ui.run, loss_history=list(ui.run.loss_history))
        # the run's status goes out before this tick's scene and frame updates: after a cancel the
        # restored result redraws a lot, and the status must not wait behind it in the browser
        # (the message too: after a run the studio adds what it kept to the worker's message)
        if run.updates != self._run_shown or run.message != self._msg_shown or (not run.running and self._run_shown >= 0):
            self._show_run(run)
        if body_dirty:
            self.view.set_body(tr.body)
            frame_dirty = True
        if scene_dirty:
            self.view.set_camera(tr.world_from_camera, tr.est.image_size, tr.est.intrinsics)
            self.view.set_boxes(self.session.edits.boxes, ui.selected_box)
            self.view.set_foot_paths(tr, ui)
        if frame_dirty and frame_due_later:
            with ui.lock:
                ui.frame_dirty = True  # shown at the next allowed tick
            frame_dirty = False
        if frame_dirty:
            img = self._overlay(tr, ui.frame)
            p.image.image = img
            # stamped as it goes out, not at the tick's start: drawing the overlay takes a varying
            # while on a busy CPU, and the spacing that counts is the one the browser sees
            self._last_shown = time.time()
            self.view.show_frame(tr, ui, img)
            bad = ui.frame in self.session.edits.bad_frames
            p.frame_info.content = (f"Frame **{ui.frame}** / {tr.n_frames - 1} · {ui.frame / tr.est.fps:.2f} s"
                                    + (" · **bad**" if bad else ""))
        if plots_dirty:
            self._show_plots(tr)

    def _follow_run(self) -> None:
        """While a run is live, show a frame of the window being optimised (its middle: the
        streamed best motion changes there; a continuous join's first frame is already fixed)."""
        ui = self.ui
        with ui.lock:
            run = ui.run
            if not (run.running and ui.follow_run and run.window_starts):
                return
            k = int(np.clip(run.window, 0, len(run.window_starts) - 1))
            if self._followed == (self._runs, k):
                return
            self._followed = (self._runs, k)
            target = int(np.clip(run.window_starts[k] + run.window_frames // 2, 0, self.tracks.n_frames - 1))
            ui.frame = target
            ui.frame_dirty = True
        self.panels.frame.value = target

    def _overlay(self, tr: Tracks, t: int) -> np.ndarray:
        img = self.frames.frame(t)
        if self.ui.show_keypoints:
            _, lm2, c2 = tr.est.landmarks()
            img = draw_points(img, lm2[t], self.frames.scale, KEYPOINT_RGB, valid=c2[t] > 0)
        if tr.phys_landmarks is not None and self.ui.show_phys and np.isfinite(tr.phys_landmarks[t]).all():
            px = core.project_world(tr.world_from_camera, tr.est.intrinsics, tr.phys_landmarks[t])
            img = draw_points(img, px, self.frames.scale, REPROJECTED_RGB, radius=2)
        if t in self.session.edits.bad_frames:
            img = draw_bad_banner(img)
        return img

    def _show_run(self, run) -> None:
        p = self.panels
        self._run_shown = run.updates if run.running else -1
        self._msg_shown = run.message
        if run.n_windows:
            d = optimize.settings_with(self.session.edits.settings)
            per_window = max(d.basin_steps * max(d.iterations, 1), 1)
            done = run.window + min((run.basin * d.iterations + run.iteration) / per_window, 1.0)
            p.progress.value = float(np.clip(100.0 * done / run.n_windows, 0, 100)) if run.running else 100.0
        if run.updates or np.isfinite(run.best_loss):
            p.run_info.content = (f"{run.message}  \nloss {run.loss:.4g} · best {run.best_loss:.4g} · "
                                  f"{run.updates} updates")
        else:  # before the first evaluation ("loss nan" told a new user nothing)
            p.run_info.content = run.message or "No run yet: press Reconstruct."
        if run.loss_history:
            h = np.asarray(run.loss_history, float)
            p.loss_plot.data = (np.arange(len(h), dtype=float), h)

    def _show_plots(self, tr: Tracks) -> None:
        p = self.panels
        bad = self.session.bad_mask(tr.n_frames)
        x = np.arange(tr.n_frames, dtype=float)
        err = core.per_frame_2d_error_px(tr, bad)
        skate = core.skate_flags(tr.body, tr.phys_qpos).astype(float) if tr.phys_qpos is not None else np.zeros(tr.n_frames)
        scale = np.nanmax(err) if np.isfinite(err).any() else 1.0
        p.frame_plot.data = (x, np.nan_to_num(err), skate * scale, bad.astype(float) * scale)
        if tr.result is not None and self._metrics_text is not tr.result:
            est, ref = core.result_inputs(tr)
            rep = core.metrics_report(tr.result, est, ref)
            p.metrics.content = panels.metrics_markdown(rep, ref is not None)
            self._metrics_text = tr.result
            p.results_info.content = self._results_info()
        elif tr.result is None and self._metrics_text is not None:
            p.metrics.content = "Run a reconstruction to see metrics."
            self._metrics_text = None


def is_partial(result) -> bool:
    """A cancelled run's result (the frames after the cancel are the kinematic input)."""
    return bool((getattr(result, "settings", None) or {}).get("cancelled"))


def _when(path) -> str:
    try:
        return time.strftime("%Y-%m-%d %H:%M", time.localtime(Path(path).stat().st_mtime))
    except (OSError, TypeError):
        return "this session"


def describe(result, path=None) -> str:
    """'of 2025-06-01 14:03, frames 0–89 (90 frames, 3.00 s)' for a result (saved at path)."""
    a = core.result_start(result)
    n = result.n_frames
    when = _when(path) if path is not None else "this session"
    text = f"of {when}, frames {a}–{a + n - 1} ({n} frames, {n / result.fps:.2f} s)"
    if is_partial(result):
        done = int(result.settings.get("frames_done") or 0)
        text += f", optimised up to frame {a + max(done - 1, 0)}"
    return text


def loaded_message(result, path) -> str:
    """The status line of a project reopened with a result."""
    kind = "cancelled partial run" if is_partial(result) else "complete run"
    loss = np.asarray(result.loss_history, float)
    best = f"; best loss {np.nanmin(loss):.4g}" if loss.size and np.isfinite(loss).any() else ""
    return f"Loaded the result {describe(result, path)}: a {kind}{best}. Press Reconstruct to run again."
