"""Windowed Basin-BFGS over PD targets and the initial state (paper §3.4-3.6).

Each window covers F frames (window_steps rounded to whole frames). Variables per window:
  - PD-target offsets at every video frame (F+1 knots x 16 joints x 3, radians) from the kinematic
    joint rotations; linearly interpolated to the simulation steps between frames. One knot per
    frame instead of per step keeps BFGS's curvature pairs small (48 (F+1) + 108 variables
    instead of 48 S) while the targets stay far smoother than the PD response time.
  - initial-state offsets: root position (3, m), root and joint rotations (3 + 48, rad), and
    velocities (54) from the kinematic pose and its finite-difference velocity.
Windows run in order; window k > 0 starts from the simulated state of window k-1 at its first frame
(continuous joins: its initial state is not a variable, one continuous simulation with no seam;
soft joins: it may move off that state at a penalty). Overlapping windows give each window a
look-ahead past the join.
Local search: BFGS with a backtracking line search (`bfgs`; scipy's Wolfe search stalls on the
contact kinks); global: basin hopping with the Metropolis criterion (`basin`, own loop, so progress
and cancel reach every evaluation). Several basin candidates and line-search trial points can go to
the objective in one batched call (Settings.basin_candidates, line_search_trials; for a GPU).
"""
from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import basin, skeleton
from .errors import Cancelled

# the compiled window objective lives in kernel.py; optimize hands its names on (parallel, the
# benches and the tests reach them here)
from .kernel import (  # noqa: F401
    JOIN_POSE_WEIGHT,
    JOIN_VEL_WEIGHT,
    WindowKernel,
    WindowObjective,
    cached_objective,
    sim_options,
    window_kernel,
)

# Settings and the presets live in settings.py; optimize hands them on, so `optimize.Settings`,
# `optimize.PRESETS` keep working for the CLI, the studio and scripts written against them
from .settings import DEFAULT_PRESET, FIRST_GUESSES, JOINS, PRESETS, Settings, settings_with  # noqa: F401
from .stitch import Checkpoint, OptimizeResult, Stitcher
from .window_inputs import N_INIT, DecisionLayout, WindowArgs, WindowPlan

if TYPE_CHECKING:
    import mujoco

    from .clip_setup import Setup




def first_guess_knots(setup: Setup, settings: Settings, model: mujoco.MjModel) -> np.ndarray:
    """(T, 16, 3) rad: the PD-target offsets each window's search starts from (Settings.first_guess)."""
    T = setup.kin_qpos_frames.shape[0]
    if settings.first_guess == "kinematic":
        return np.zeros((T, skeleton.N_JOINTS, 3))
    from . import feedforward

    return feedforward.feedforward_offsets(model, setup.kin_qpos_frames, setup.fps, settings.kp,
                                           setup.scene.friction)[0]


def smooth_noise(rng: np.random.Generator, frames: int, dims: int, std: float, sigma_frames: float) -> np.ndarray:
    """(frames, dims) Gaussian noise of standard deviation std, low-passed over frames (sigma in
    frames; 0 = white) and rescaled to keep std."""
    e = rng.normal(0.0, 1.0, (frames, dims))
    if sigma_frames > 0 and frames > 1:
        from scipy.ndimage import gaussian_filter1d

        e = gaussian_filter1d(e, sigma_frames, axis=0, mode="nearest")
        e = e / max(float(e.std()), 1e-12)
    return std * e


def window_start_point(n_vars: int, plan: WindowPlan, start: int, guess: np.ndarray,
                       prev: tuple[int, np.ndarray] | None) -> np.ndarray:
    """A window's first point: its knots from the first guess (T, 16, 3), those it shares with the
    previous window (prev = (its start, its best x)) from that solution; initial-state offsets 0."""
    F = plan.frames
    layout = DecisionLayout(F)
    x0 = np.zeros(n_vars)
    knots = guess[start: start + F + 1].copy()
    if prev is not None:
        p_start, p_x = prev
        shift = start - p_start
        shared = F + 1 - shift
        if 0 < shared:
            knots[:shared] = layout.knots(p_x)[shift:]
    x0[layout.knot_slice] = knots.reshape(-1)
    return x0


@dataclasses.dataclass
class Progress:
    window: int  # 0-based
    n_windows: int
    basin: int  # 0-based local search in this window (the first of its round when basins are batched)
    iteration: int  # BFGS steps taken in this basin round, summed over its batched searches
    evaluations: int  # loss evaluations in this window so far
    loss: float  # loss of the latest evaluation
    best_loss: float  # best loss of this window so far
    qpos_frames: np.ndarray | None  # (T, 71) best motion so far for the whole clip (kinematic past it)
    elapsed_s: float = 0.0


def lookahead_frames(fps: float, settings: Settings) -> int:
    """Frames each window looks past the next window's start: Settings.lookahead_s at fps."""
    return max(0, int(round(settings.lookahead_s * fps)))


def plan_windows(n_frames: int, fps: float, settings: Settings) -> WindowPlan:
    n = max(1, int(round(1.0 / (fps * settings.sim_dt_s))))
    dt = 1.0 / (fps * n)
    F = max(1, settings.window_steps // n)
    F = min(F, n_frames - 1)
    stride = max(1, F - lookahead_frames(fps, settings))
    starts = list(range(0, max(1, n_frames - 1 - F) + 1, stride))
    if starts[-1] + F < n_frames - 1:
        starts.append(n_frames - 1 - F)
    return WindowPlan(n, dt, F, starts)


def _single(obj: WindowObjective, x, args):
    """basin.Evaluator's one-row call: (f, g, per-frame qpos, the rollout aux)."""
    f, g, aux = obj.value_and_grad(x, args)
    return f, g, aux[0], aux


def _window_args(setup, plan: WindowPlan, start: int, base_q0, base_v0, free_init: bool,
                 join_weight: float = 0.0, start_target: np.ndarray | None = None,
                 prev_landmarks_m: np.ndarray | None = None) -> WindowArgs:
    """The loss's per-window arguments: initial state (base + offsets where free_init), the
    window's kinematic poses, 2D keypoints, confidences, good-frame mask, the weight of the
    join penalty on the initial-state offsets (1 for a soft join, else 0) and, where given, the PD
    target (16, 3) rad the window's first knot is pinned to (its predecessor's at the join) and the
    simulated landmarks (2, L, 3) m of the two frames before the window, for the jerk term."""
    sl = slice(start, start + plan.frames + 1)
    mask = (~setup.bad_frames[sl]).astype(np.float64)
    pinned = start_target is not None
    has_prev = prev_landmarks_m is not None
    return WindowArgs(base_q0=np.asarray(base_q0), base_v0=np.asarray(base_v0),
                      free_init=np.float64(1.0 if free_init else 0.0), kin_q=setup.kin_qpos_frames[sl],
                      keypoints_2d=setup.keypoints_2d[sl], confidence=setup.confidence[sl], mask=mask,
                      join_weight=np.float64(join_weight),
                      start_target=np.asarray(start_target, np.float64) if pinned else np.zeros((skeleton.N_JOINTS, 3)),
                      pin_target=np.float64(1.0 if pinned else 0.0),
                      prev_landmarks_m=(np.asarray(prev_landmarks_m, np.float64) if has_prev
                                        else np.zeros((2, skeleton.N_LANDMARKS, 3))),
                      prev_weight=np.float64(1.0 if has_prev else 0.0))


def run_fingerprint(setup: Setup, settings: Settings, plan: WindowPlan) -> str:
    """Hash of everything a window's result depends on (inputs, body, scene, settings but the
    optimiser mode, plan): a checkpoint resumes only the run that wrote it."""
    import hashlib

    h = hashlib.sha256()
    fields = {k: v for k, v in dataclasses.asdict(settings).items() if k != "mode"}
    h.update(repr((sorted(fields.items()), dataclasses.astuple(plan))).encode())
    h.update(setup.body.to_json().encode())
    h.update(setup.scene.to_json().encode())
    for a in (setup.kin_qpos_frames, setup.kin_qvel_frames, setup.keypoints_2d, setup.confidence,
              setup.bad_frames, np.asarray(setup.intrinsics)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def optimize(setup: Setup, settings: Settings, progress: Callable[[Progress], None] | None = None,
             cancel: Callable[[], bool] | None = None, objective: WindowObjective | None = None,
             resume: Checkpoint | None = None, on_window: Callable[[Checkpoint], None] | None = None) -> OptimizeResult:
    """Run windowed Basin-BFGS, one window after the other (`_solve_window`). Returns the stitched
    per-step qpos/qvel/targets, per-frame qpos, loss history and whether it was cancelled
    (stitch.OptimizeResult). Cancel keeps the best result so far (the rest of the clip is then
    simulated with the kinematic targets).

    on_window receives a Checkpoint after each finished window; `resume` (one such checkpoint of
    the same run) skips the windows it holds. Each window draws its basin-hopping perturbations
    from its own seed, so a resumed run gives exactly the uninterrupted run's result."""
    from .errors import InputError

    if settings.join not in JOINS:
        raise InputError(None, f"unknown window join {settings.join!r}.", f"use one of {', '.join(JOINS)}.", "join")
    if settings.first_guess not in FIRST_GUESSES:
        raise InputError(None, f"unknown first guess {settings.first_guess!r}.",
                         f"use one of {', '.join(FIRST_GUESSES)}.", "first_guess")
    T = setup.kin_qpos_frames.shape[0]
    plan = plan_windows(T, setup.fps, settings)
    obj = objective or cached_objective(setup, settings, plan)
    guess = first_guess_knots(setup, settings, obj.model)
    prev: tuple[int, np.ndarray] | None = None
    fingerprint = run_fingerprint(setup, settings, plan) if (resume is not None or on_window is not None) else ""
    t0 = time.time()
    stitch = Stitcher(plan, setup.kin_qpos_frames)
    first = 0
    if resume is not None:
        if resume.fingerprint != fingerprint:
            raise InputError("checkpoint", "the checkpoint was written by a run with other inputs or settings.",
                             "run with the same estimates, scene and settings, or start afresh without resuming.")
        first = resume.windows_done
        if first and settings.warm_start and resume.last_x.size:
            prev = (plan.starts[first - 1], resume.last_x)
        stitch = Stitcher.resumed(plan, resume)
    cancelled = nonfinite = False
    for wi in range(first, len(plan.starts)):
        x_best, cancelled, nonfinite = _solve_window(obj, setup, settings, plan, wi, stitch, guess,
                                                     prev if settings.warm_start else None, progress, cancel, t0)
        prev = (plan.starts[wi], x_best)
        if cancelled or nonfinite:
            break
        if on_window is not None:
            on_window(stitch.checkpoint(fingerprint, wi + 1, x_best))
    return stitch.result(obj.options, obj.model, cancelled, nonfinite)


def _solve_window(obj: WindowObjective, setup, settings: Settings, plan: WindowPlan, wi: int, stitch: Stitcher,
                  guess: np.ndarray, prev: tuple[int, np.ndarray] | None, progress, cancel,
                  t0: float) -> tuple[np.ndarray, bool, bool]:
    """Basin-hop window wi (its start from the first guess and, warm-started, prev = (previous
    window's start, its best x)), then keep its frames up to the next window's start in stitch.
    Returns (its best point, cancelled, nonfinite); a non-finite window keeps nothing."""
    start = plan.starts[wi]
    t_window = time.time()
    rng = np.random.default_rng([settings.seed, wi])
    soft = wi > 0 and settings.join == "soft"
    free = wi == 0 or soft
    if wi > 0:
        base_q0, base_v0 = stitch.state_at(start)
    else:
        base_q0, base_v0 = setup.kin_qpos_frames[0], setup.kin_qvel_frames[0]
    args = _window_args(setup, plan, start, base_q0, base_v0, free, 1.0 if soft else 0.0,
                        stitch.next_target() if wi > 0 else None,
                        stitch.landmarks_before(setup.body, start) if wi > 0 else None)
    counters = {"basin": 0, "iter": 0}

    def on_best(ev):
        if progress is not None:
            progress(Progress(wi, len(plan.starts), counters["basin"], counters["iter"], ev.evaluations,
                              ev.best_f, ev.best_f, stitch.preview([(start, ev.best_frames)]), time.time() - t0))

    def on_step(basin_index, steps_taken):
        counters["basin"], counters["iter"] = basin_index, steps_taken
        stitch.history.append(ev.best_f)

    layout = obj.layout

    def perturb(x, rng):
        x = x.copy()
        x[layout.knot_slice] += smooth_noise(rng, plan.frames + 1, 3 * skeleton.N_JOINTS, settings.basin_stepsize_rad,
                                             settings.basin_smooth_frames).reshape(-1)
        if free:
            x[layout.init_slice] += rng.normal(0, 0.1 * settings.basin_stepsize_rad, N_INIT)
        return x

    mask = None
    if not free:
        mask = np.ones(obj.n_vars)
        mask[layout.init_slice] = 0.0
    ev = basin.Evaluator(lambda x: _single(obj, x, args), lambda X: obj.value_and_grad_rows(X, args, with_aux=True),
                         basin.batch_rows(settings), cancel, on_best, mask)
    x0 = window_start_point(obj.n_vars, plan, start, guess, prev)
    kin_root = args.kin_q[:, :3]
    guard_round = dataclasses.replace(settings, basin_steps=1)
    cancelled = False
    try:
        basin.basin_hopping(ev, x0, settings, rng, perturb, on_step)
        for _ in range(settings.guard_rounds if settings.guard_root_m > 0 else 0):
            if ev.best_frames is None or window_root_error_m(ev.best_frames, kin_root) <= settings.guard_root_m:
                break
            stitch.guarded.add(wi)
            # one more local search from the best point with fresh curvature pairs: the window's
            # search had stalled (a line search that failed on a contact kink, or curvature pairs
            # of the basin it left). No perturbation: on 4 s of Bandai walk, searches from
            # perturbed starts (0.05 or 0.1 rad) never ended below the best point in these rounds.
            # A round of one basin starts at x and accepts its result: it draws nothing from rng
            basin.basin_hopping(ev, ev.best_x, guard_round, rng, perturb, on_step)
    except Cancelled:
        cancelled = True
    stitch.evaluations += ev.evaluations
    stitch.objective_calls += ev.calls
    stitch.window_work.append((wi, time.time() - t_window, ev.calls))
    best_f, best_aux = ev.best_f, ev.best_aux
    if best_aux is None:
        # cancelled before the first evaluation: simulate the start point (a search keeps its
        # best point's rollout, batched or not)
        if ev.best_x is None:
            # loss + gradient, not the forward alone: that one may never have been compiled, and
            # compiling it made a cancel between windows take 16 s in the studio
            best_f, _, best_aux = obj.value_and_grad(x0, args)
        else:
            best_aux = obj.value_and_grad(ev.best_x, args)[2]
    x_best = np.asarray(ev.best_x if ev.best_x is not None else x0)
    if not np.isfinite(best_f):
        # every point of this window simulated to NaN/inf: keep the finished windows (the rest of
        # the clip stays kinematic, as after a cancel) and say so, rather than go on from NaN
        return x_best, cancelled, True
    # keep this window up to the next window's start (or to its end for the last one)
    stop = plan.starts[wi + 1] if wi + 1 < len(plan.starts) and not cancelled else start + plan.frames
    stitch.keep(start, stop, best_aux, joined=soft)
    if progress is not None:
        progress(Progress(wi, len(plan.starts), counters["basin"], counters["iter"], ev.evaluations,
                          best_f, best_f, stitch.qpos_frames.copy(), time.time() - t0))
    return x_best, cancelled, False


def window_root_error_m(qpos_frames: np.ndarray, kin_root_m: np.ndarray) -> float:
    """Largest distance (m) of a window's simulated root, qpos_frames (F+1, 71), from the kinematic
    root (F+1, 3) over its frames: what the fall guard compares with Settings.guard_root_m."""
    return float(np.max(np.linalg.norm(np.asarray(qpos_frames)[:, :3] - kin_root_m, axis=-1)))

