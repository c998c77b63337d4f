"""The studio's GUI: a dataclass of handles, built once. Wiring lives in studio.py."""
from __future__ import annotations

import dataclasses

import numpy as np
import viser
import viser.uplot as uplot

from diffphy_core import optimize, placement

#: advanced settings shown as number fields: name -> (label, step, min, hover text); defaults come
#: from the default preset (optimize.PRESETS). Labels say the unit; the loss symbols are those of
#: docs/method.md (L = w_r L_r + w_j L_j + w_i L_i + w_l L_l + w_s L_s + w_a L_a).
ADVANCED_FIELDS = {
    "window_steps": ("Window length (sim steps)", 10, 10,
                     "simulation steps per optimised window, rounded down to whole video frames; shorter windows "
                     "re-anchor the body to the kinematic track more often"),
    "lookahead_s": ("Window look-ahead (s)", 0.01, 0.0,
                    "seconds each window looks ahead past the next window's start (rounded to whole frames)"),
    "basin_steps": ("Searches per window", 1, 1, "local BFGS searches per window (basin hopping, the first from the first guess, each other from a perturbed basin)"),
    "iterations": ("BFGS steps per search", 1, 1, "BFGS steps of each local search"),
    "basin_candidates": ("Searches per batch (0 = auto)", 1, 0,
                         "local searches batched per round; 0 = auto (all basins at once on a GPU, 1 on a CPU)"),
    "line_search_trials": ("Line-search trials (0 = auto)", 1, 0,
                           "step lengths per batched line-search call; 0 = auto (2 on a GPU, 1 on a CPU)"),
    "sim_dt_s": ("Sim step (s)", 0.0005, 0.0005,
                 "simulation time step in seconds, adjusted so a video frame is a whole number of steps"),
    "solver_iterations": ("Contact-solver iterations", 1, 1,
                          "Newton iterations of the contact solver per step, at most; the gradient is exact once it "
                          "converges (10 did on the demo, 4 did not)"),
    "kp": ("PD stiffness kp (N·m/rad)", 10.0, 0.0, "proportional gain of the joint PD controllers"),
    "kd": ("PD damping kd (N·m·s/rad)", 0.5, 0.0, "damping gain of the joint PD controllers"),
    "w_root": ("Root weight w_r (1/m²)", 0.1, 0.0,
               "weight of L_r: mean squared distance (m²) of the simulated to the kinematic pelvis"),
    "w_joint": ("Joint weight w_j (1/rad)", 0.01, 0.0,
                "weight of L_j: mean rotation distance (rad) of the simulated to the kinematic joints"),
    "w_image": ("Image weight w_i (1/px²)", 0.001, 0.0,
                "weight of L_i: confidence-weighted mean squared pixel distance of the projected body to the "
                "2D keypoints"),
    "w_limit": ("Limit weight w_l (1/rad²)", 0.001, 0.0,
                "weight of L_l: mean squared violation (rad²) of the anatomical joint limits"),
    "w_slide": ("Foot-slide weight w_s (1/m²)", 10.0, 0.0,
                "weight of L_s: feet touching the floor (within 5 mm) that move between frames (m²); 0 = off"),
    "w_smooth": ("Smoothness w_a (1/rad²)", 0.01, 0.0,
                 "weight of L_a: second differences (rad²) of the PD targets over frames; 0 = off"),
    "w_jerk": ("Jerk weight w_v (1/m²)", 1.0, 0.0,
               "weight of L_v: third differences (m²) of the simulated landmarks over frames; 0 = off"),
    "w_root_vel": ("Root-velocity weight w_rv (s²/m²)", 1.0, 0.0,
                   "weight of L_rv: squared difference ((m/s)²) of the simulated to the kinematic root velocity; 0 = off"),
    "w_landmark": ("Landmark weight w_p (1/m²)", 1.0, 0.0,
                   "weight of L_p: mean squared world distance (m²) of the simulated to the kinematic landmarks; 0 = off"),
    "target_lowpass": ("PD-target low-pass (passes)", 1, 0,
                       "passes of a [1, 2, 1] / 4 filter over frames on the PD targets (kinematic rotation + offset), so they "
                       "cannot jerk from one frame to the next (default 1); 0 = off (free per-frame targets, the paper)"),
    "guard_root_m": ("Fall guard distance (m)", 0.01, 0.0,
                     "a window whose simulated root leaves the kinematic root by more than this is searched again; 0 = off"),
    "guard_rounds": ("Fall guard rounds", 1, 0,
                     "at most this many more local searches (from the best point) for a window the fall guard catches; 0 = off"),
    "seed": ("Random seed", 1, 0, "seed of the basin-hopping perturbations (same seed, same result)"),
}

#: advanced settings shown as dropdowns: name -> (label, options, hover text)
ADVANCED_CHOICES = {
    "join": ("Window join", ("continuous", "soft"),
             "continuous: each window starts at the previous window's simulated state (one continuous "
             "simulation); soft: its start may move off that state at a penalty (corrects drift, small jumps)"),
    "first_guess": ("First guess", ("contact", "kinematic"),
                    "where each window's PD targets start: contact = kinematic targets plus a contact-aware "
                    "inverse dynamics; kinematic = the kinematic targets alone (the paper)"),
    "placement": ("Placement", placement.PLACEMENTS,
                  "where the 3D joints sit in the camera frame: keypoints = the translation their 2D keypoints "
                  "imply (an estimator's distance is off by per cent); estimator = the estimates' own"),
    "mode": ("Window mode", ("auto", "sequential", "parallel"),
             "sequential (auto): windows in order, one continuous simulation; parallel: all windows batched, "
             "joined at a penalty (the output jumps at joins)"),
}


@dataclasses.dataclass
class Panels:
    frame: viser.GuiSliderHandle
    play: viser.GuiCheckboxHandle
    fps: viser.GuiNumberHandle
    image: viser.GuiImageHandle
    frame_info: viser.GuiMarkdownHandle
    show_kin: viser.GuiCheckboxHandle
    show_phys: viser.GuiCheckboxHandle
    show_keypoints: viser.GuiCheckboxHandle
    side_by_side: viser.GuiCheckboxHandle
    undo: viser.GuiButtonHandle
    redo: viser.GuiButtonHandle
    # ground
    ground_estimate: viser.GuiButtonHandle
    ground_gizmo: viser.GuiCheckboxHandle
    ground_pos: viser.GuiVector3Handle
    ground_rot_deg: viser.GuiVector3Handle
    # boxes
    box_select: viser.GuiDropdownHandle
    box_add: viser.GuiButtonHandle
    box_under_feet: viser.GuiButtonHandle
    box_delete: viser.GuiButtonHandle
    box_center: viser.GuiVector3Handle
    box_size: viser.GuiVector3Handle
    # bad frames
    bad_mark: viser.GuiButtonHandle
    bad_clear: viser.GuiButtonHandle
    bad_from: viser.GuiNumberHandle
    bad_to: viser.GuiNumberHandle
    bad_mark_range: viser.GuiButtonHandle
    bad_clear_range: viser.GuiButtonHandle
    bad_info: viser.GuiMarkdownHandle
    # body
    height: viser.GuiNumberHandle
    mass: viser.GuiNumberHandle
    # reconstruct
    run: viser.GuiButtonHandle
    cancel: viser.GuiButtonHandle
    progress: viser.GuiProgressBarHandle
    run_info: viser.GuiMarkdownHandle
    range_from: viser.GuiNumberHandle
    range_to: viser.GuiNumberHandle
    range_info: viser.GuiMarkdownHandle
    advanced: dict  # name -> number field or dropdown (ADVANCED_FIELDS, ADVANCED_CHOICES)
    loss_plot: viser.GuiUplotHandle
    # results
    results_info: viser.GuiMarkdownHandle
    metrics: viser.GuiMarkdownHandle
    frame_plot: viser.GuiUplotHandle
    exports: dict
    record: viser.GuiButtonHandle
    # files
    upload_video: viser.GuiUploadButtonHandle
    upload_estimates: viser.GuiUploadButtonHandle
    estimate_video: viser.GuiButtonHandle
    estimate_progress: viser.GuiProgressBarHandle
    files_info: viser.GuiMarkdownHandle
    warnings: viser.GuiMarkdownHandle


def build(server: viser.ViserServer, n_frames: int, fps: float, image: np.ndarray, exporters) -> Panels:
    g = server.gui
    last = max(n_frames - 1, 1)
    h: dict = {}
    h["frame"] = g.add_slider("Frame", min=0, max=last, step=1, initial_value=0)
    with g.add_folder("Playback"):
        h["play"] = g.add_checkbox("Play", initial_value=False)
        h["fps"] = g.add_number("Playback fps", initial_value=float(fps), min=1.0, max=240.0, step=1.0)
        h["show_kin"] = g.add_checkbox("Kinematic body (blue)", initial_value=True)
        h["show_phys"] = g.add_checkbox("Physics body (orange)", initial_value=True)
        h["show_keypoints"] = g.add_checkbox("2D keypoints", initial_value=True)
        h["side_by_side"] = g.add_checkbox("Side by side", initial_value=False)
    h["image"] = g.add_image(image, label="Video frame", format="jpeg")
    h["frame_info"] = g.add_markdown("")
    with g.add_folder("History"):
        h["undo"] = g.add_button("Undo", icon=viser.Icon.ARROW_BACK_UP)
        h["redo"] = g.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP)
    tabs = g.add_tab_group()
    with tabs.add_tab("Edit", viser.Icon.PENCIL):
        with g.add_folder("Ground"):
            h["ground_estimate"] = g.add_button(
                "Estimate ground", hint="the tilt from the video's vertical lines (door and window frames, walls) "
                                        "where it shows some, else from the feet's still contacts; the height from the feet")
            h["ground_gizmo"] = g.add_checkbox("Show camera gizmo", initial_value=False)
            h["ground_pos"] = g.add_vector3("Camera position (m)", initial_value=(0.0, 0.0, 0.0), step=0.01)
            h["ground_rot_deg"] = g.add_vector3("Camera rotation xyz (deg)", initial_value=(0.0, 0.0, 0.0), step=0.5)
        with g.add_folder("Boxes"):
            h["box_select"] = g.add_dropdown("Box", options=("none",), initial_value="none")
            h["box_add"] = g.add_button("Add box")
            h["box_under_feet"] = g.add_button(
                "Place box under the feet at this frame", icon=viser.Icon.STAIRS_UP,
                hint="a box whose top is the lowest foot point of this frame's kinematic pose, centred under "
                     "the feet and reaching down to the ground (a step or platform the person stands on)")
            h["box_delete"] = g.add_button("Delete box", color="red")
            h["box_center"] = g.add_vector3("Box centre (m)", initial_value=(0.0, 0.0, 0.0), step=0.01)
            h["box_size"] = g.add_vector3("Box size (m)", initial_value=(0.4, 0.4, 0.4), step=0.01, min=(0.011,) * 3)
        with g.add_folder("Bad frames"):
            h["bad_mark"] = g.add_button("Mark frame bad (B)")
            h["bad_clear"] = g.add_button("Clear frame")
            h["bad_from"] = g.add_number("From frame", initial_value=0, min=0, max=max(n_frames - 1, 0), step=1)
            h["bad_to"] = g.add_number("To frame", initial_value=0, min=0, max=max(n_frames - 1, 0), step=1)
            h["bad_mark_range"] = g.add_button("Mark range bad")
            h["bad_clear_range"] = g.add_button("Clear range")
            h["bad_info"] = g.add_markdown("Bad frames: none")
        with g.add_folder("Body"):
            h["height"] = g.add_number("Height (m)", initial_value=1.75, min=0.5, max=2.5, step=0.01)
            h["mass"] = g.add_number("Mass (kg)", initial_value=70.0, min=10.0, max=300.0, step=0.5)
    with tabs.add_tab("Reconstruct", viser.Icon.PLAYER_PLAY):
        h["run"] = g.add_button("Reconstruct", color="green")
        h["cancel"] = g.add_button("Cancel", color="red", disabled=True)
        h["progress"] = g.add_progress_bar(0.0, animated=False)
        h["run_info"] = g.add_markdown("No run yet: press Reconstruct.")
        with g.add_folder("Time range"):
            hint = "the run reconstructs only these frames (inclusive); the rest of the clip stays kinematic"
            h["range_from"] = g.add_number("Run from frame", initial_value=0, min=0, max=last, step=1, hint=hint)
            h["range_to"] = g.add_number("Run to frame", initial_value=last, min=0, max=last, step=1, hint=hint)
            h["range_info"] = g.add_markdown("")
        h["loss_plot"] = g.add_uplot(
            data=(np.zeros(1), np.zeros(1)),
            series=(uplot.Series(label="iteration"), uplot.Series(label="best loss", stroke="orange", width=2)),
            title="Best loss per iteration (each window restarts)", aspect=1.6, scales={"x": {"time": False}})
        adv = {}
        with g.add_folder("Advanced", expand_by_default=False):
            d = optimize.PRESETS[optimize.DEFAULT_PRESET]
            for name, (label, step, lo, tip) in ADVANCED_FIELDS.items():
                adv[name] = g.add_number(label, initial_value=getattr(d, name), step=step, min=lo, hint=tip)
            for name, (label, options, tip) in ADVANCED_CHOICES.items():
                adv[name] = g.add_dropdown(label, options=options, initial_value=getattr(d, name), hint=tip)
        h["advanced"] = adv
    with tabs.add_tab("Results", viser.Icon.CHART_LINE):
        h["results_info"] = g.add_markdown("")
        h["metrics"] = g.add_markdown("Run a reconstruction to see metrics.")
        h["frame_plot"] = g.add_uplot(
            data=(np.arange(max(n_frames, 2), dtype=float),) + (np.zeros(max(n_frames, 2)),) * 3,
            series=(uplot.Series(label="frame"), uplot.Series(label="2D error px", stroke="orange"),
                    uplot.Series(label="foot skate", stroke="red"), uplot.Series(label="bad", stroke="gray")),
            title="Per frame", aspect=1.6, scales={"x": {"time": False}})
        ex = {}
        with g.add_folder("Export"):
            for fmt in exporters:
                ex[fmt] = g.add_button(f"Download {fmt.upper()}", icon=viser.Icon.DOWNLOAD)
            h["record"] = g.add_button("Download recording (.viser)", icon=viser.Icon.DOWNLOAD)
        h["exports"] = ex
    with tabs.add_tab("Files", viser.Icon.FOLDER):
        h["upload_video"] = g.add_upload_button("Upload video", icon=viser.Icon.UPLOAD, mime_type="video/*")
        h["upload_estimates"] = g.add_upload_button("Upload estimates", icon=viser.Icon.UPLOAD)
        h["estimate_video"] = g.add_button(
            "Estimate from video", icon=viser.Icon.WAND, disabled=True,
            hint="run MediaPipe Pose on the video uploaded alone and load the estimates with it (MediaPipe's "
                 "environment is made on first use: about 250 MB to download once)")
        h["estimate_progress"] = g.add_progress_bar(0.0, animated=True, visible=False)
        h["files_info"] = g.add_markdown("")
        with g.add_folder("Plausibility of the clip"):
            h["warnings"] = g.add_markdown("")
    return Panels(**h)


def frame_ranges(frames) -> str:
    """'3–5, 9' for [3, 4, 5, 9]."""
    frames = sorted(frames)
    if not frames:
        return "none"
    out, start, prev = [], frames[0], frames[0]
    for f in frames[1:] + [None]:
        if f is not None and f == prev + 1:
            prev = f
            continue
        out.append(f"{start}" if start == prev else f"{start}–{prev}")
        if f is not None:
            start = prev = f
    return ", ".join(out)


#: rows of the Results table: metrics.report key -> label with its unit (the order of metrics.TABLE_COLUMNS)
METRIC_LABELS = {
    "mpjpe_g": "MPJPE-G (mm)", "mpjpe": "MPJPE (mm)", "mpjpe_pa": "PA-MPJPE (mm)", "mpjpe_2d": "2D error (px)",
    "tv": "Jitter TV (m)", "foot_skate_pct": "Foot skate (%)", "contact_pct": "Foot contact (%)",
    "penetration_mm": "Penetration, mean (mm)", "penetration_max_mm": "Penetration, max (mm)",
    "continuity_max_mm": "Largest jump (mm)", "fell": "Fell",
}


def _cell(key: str, v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    return f"{v:.3f}" if key == "tv" else f"{v:.1f}"


def metrics_markdown(rep: dict, has_reference: bool) -> str:
    """The report as a markdown table with one metric per row and one column per track: two
    value columns fit the side panel, where a row per track with eleven columns was cut off."""
    rows = [k for k in METRIC_LABELS if any(k in (rep.get(r) or {}) for r in ("kinematics", "physics"))]
    lines = ["| Metric | Kinematic | Physics |", "|:--|--:|--:|"]
    for k in rows:
        lines.append(f"| {METRIC_LABELS[k]} | {_cell(k, rep['kinematics'].get(k))} | "
                     f"{_cell(k, rep['physics'].get(k))} |")
    note = ("MPJPE rows: against the clip's ground truth." if has_reference else
            "No ground truth for this clip, so no MPJPE rows (the built-in demo has one).")
    return "\n".join(lines) + "\n\n" + note + (
        " Largest jump: of the root between simulation steps (0 = one continuous simulation); "
        "fell: the body stayed 0.3 m below the kinematic one for 1 s or more.")


def warnings_markdown(warnings) -> str:
    if not warnings:
        return "No plausibility warnings: the 2D keypoints stay in the image, the body size is plausible, " \
               "no jumps between frames and the feet meet the estimated ground."
    return f"**{len(warnings)} warning{'s' if len(warnings) > 1 else ''}:**\n\n" + "\n".join(
        f"- {w}" for w in warnings)
