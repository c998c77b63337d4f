"""Reconstruction settings: the `Settings` dataclass, the named presets (`paper`, `fast`) and the
default one; every field is a CLI flag (commands/settings_args.py) and a studio field (app/panels.py)."""
from __future__ import annotations

import dataclasses

from .losses import LossWeights

#: window joins (Settings.join) and first guesses (Settings.first_guess)
JOINS = ("continuous", "soft")
FIRST_GUESSES = ("contact", "kinematic")


@dataclasses.dataclass
class Settings:
    """Reconstruction settings; defaults are the paper's (docs/method.md; the presets below)."""

    window_steps: int = 960  # simulation steps per window (rounded down to whole frames)
    # look-ahead (s) of each window past the next window's start, round(lookahead_s * fps) frames:
    # the same time at every frame rate (a count of frames gave 60 fps video half the look-ahead)
    lookahead_s: float = 4.0 / 30.0
    basin_steps: int = 5  # local searches per window (basin hopping)
    iterations: int = 50  # BFGS iterations per local search
    sim_dt_s: float = 0.001  # simulation step (adjusted so a frame is a whole number of steps)
    kp: float = 200.0
    kd: float = 5.0
    w_root: float = 10.0
    w_joint: float = 0.1
    w_image: float = 0.01
    w_limit: float = 0.01
    w_slide: float = 0.0  # foot slide on the ground (losses.slide_loss; ours, 0 = the paper's loss)
    w_smooth: float = 0.0  # smoothness of the PD-target offsets over frames (losses.smooth_loss; ours)
    w_jerk: float = 0.0  # jerk of the simulated landmarks (losses.jerk_loss; ours)
    w_root_vel: float = 0.0  # root velocity against the kinematic root's (losses.root_velocity_loss; ours)
    w_landmark: float = 0.0  # world landmark positions against the kinematic ones (losses.landmark_loss; ours)
    # passes of the binomial low-pass [1, 2, 1] / 4 over frames that the PD targets (kinematic
    # rotation + searched offset) go through before they drive the body (sim.lowpass_knots; 0 =
    # off, the paper's free knots)
    target_lowpass: int = 0
    seed: int = 0
    basin_stepsize_rad: float = 0.05  # std of the basin-hopping perturbation of the PD targets
    basin_temperature: float = 0.05  # Metropolis temperature, relative to the current loss
    # the perturbation of the PD targets is low-passed over frames (Gaussian, this sigma; 0 = white):
    # white noise on 30 fps targets makes a stiff PD body jerk at every frame of a new start
    basin_smooth_frames: float = 2.0
    # local searches run together in one batched call per step (basin.basin_hopping): on a GPU K
    # searches cost about one, so basin_steps = K takes the time of one search. 0 = auto: on a GPU
    # every basin in one round with 2 trial step lengths per call, on a CPU one at a time (a batch
    # costs its rows there)
    basin_candidates: int = 0
    line_search_trials: int = 0  # step lengths of each line search evaluated per batched call (0 = auto)
    solver_iterations: int = 10  # Newton iterations of MJX's constraint solver per step, at most (sim.SimOptions)
    max_line_search_evals: int = 20  # evaluations without an accepted BFGS step that end a local search
    contact: str = "all"  # capsules that collide with the world: all, lower, feet (body.CONTACT_SETS)
    dtype: str = "float64"  # precision of the simulated rollout (sim.SimOptions.dtype): float64 or float32
    max_contacts: int = 0  # deepest contact points MJX keeps per step (sim.SimOptions.max_contacts; 0 = all)
    # "sequential" (windows in order: one continuous simulation), "parallel" (all windows batched,
    # joined at a penalty: the output jumps at joins), "auto" = sequential
    mode: str = "auto"
    # sequential mode, windows after the first: "continuous" starts each exactly at its predecessor's
    # simulated state (one continuous simulation); "soft" frees that initial state, starting from the
    # predecessor's, with the join penalty below on moving away from it (the paper's stitched
    # windows: a window can correct the drift it inherits, at the price of a small jump at the join)
    join: str = "continuous"
    # first guess of each window's PD targets: "contact" adds the feed-forward offsets of a
    # contact-aware inverse dynamics of the kinematic track (feedforward.py) to the kinematic
    # targets; "kinematic" starts from the kinematic targets alone (the paper)
    first_guess: str = "contact"
    # start each window's PD targets, on the frames it shares with the previous window, from that
    # window's solution (receding horizon) instead of the first guess
    warm_start: bool = True
    # fall guard: a window whose simulated root leaves the kinematic root by more than guard_root_m
    # (m, at any of its frames) is searched again, up to guard_rounds more local searches of
    # `iterations` BFGS steps from its best point, before the run moves on (0 = off, the paper)
    guard_root_m: float = 0.0
    guard_rounds: int = 0
    # where the clip's 3D joints sit in the camera frame (placement.PLACEMENTS): "keypoints" moves
    # them to the translation their 2D keypoints imply, the depth error smoothed over time (a
    # monocular estimator's distance is off by per cent); "estimator" keeps the estimator's own
    placement: str = "keypoints"

    def weights(self) -> LossWeights:
        return LossWeights(self.w_root, self.w_joint, self.w_image, self.w_limit, self.w_slide, self.w_smooth, self.w_jerk,
                           self.w_root_vel, self.w_landmark)

    def loss_shape(self) -> tuple:
        """What of these settings is compiled into a window's loss, besides the simulation options
        (kernel.sim_options): two settings that agree here and there share one compiled kernel."""
        return self.weights(), self.target_lowpass


#: named settings. "paper": the paper's constants (1 ms steps, 960-step windows, 5 basins x 50
#: BFGS iterations, kp 200 / kd 5; hours per clip on a 2-core CPU). "fast": 5 ms steps, ~0.5 s
#: windows, 2 x 15, PD gains five times stiffer, a 10x root weight and soft joins. Each measured on
#: clean mocap (bench accuracy, 2-core CPU; README, Accuracy):
#: - kp 1000 / kd 20: with the paper's kp 200 the stance leg sags under body weight (100 N m is
#:   0.5 rad of tracking error) and the body falls within a window; on 1 s of CMU walk the first
#:   window's loss after 5 BFGS steps was 9.8 with kp 200 and 1.0 with kp 1000.
#: - soft joins: on 1.83 s of CMU walk (1 s windows) MPJPE-G 186.6 -> 149.9 mm against continuous.
#: - 101-step windows (14 frames, 0.47 s at 30 fps) instead of 203: the body has half as long to
#:   drift from the mocap before the next window re-anchors it; same clip 149.9 -> 62.1 mm, in
#:   about the same time.
#: - w_root 100 instead of the paper's 10: the 2D term (px^2 x 0.01) otherwise outweighs a
#:   decimetre of root error; 62.1 -> 38.5 mm there, and 689.2 -> 47.2 mm on 4 s of Bandai walk
#:   (where 203-step windows let the body fall). TV and foot skate stayed above the input's.
#: - continuous joins (one simulation, no re-anchoring) with the terms below, measured one run
#:   each on clean CMU 02_01 walk (1.83 s) unless said (README, Accuracy):
#:   - w_slide 1000: foot skate (paper, 5 mm band) 23.6 -> 0.0 %;
#:   - w_smooth 0.1 with it: TV 0.441 -> 0.340, MPJPE-G 38.1 -> 34.3 mm (w_smooth 1.0: 44.5 mm, TV 0.375);
#:   - w_root_vel 10, on 2.5 s of Bandai walk: mean root error 192 -> 51 mm, TV 0.87 -> 0.41 (the
#:     body had been handed on from window to window with too much speed and walked ahead);
#:   - w_jerk 10 with the three above: TV 0.413 -> 0.298 (kinematics 0.286), foot skate 0.0 -> 1.8 %,
#:     MPJPE-G 30.4 -> 31.5 mm.
#: - the fall guard (5 cm) and w_joint 1.0 (the paper's 100:1 ratio of w_r to w_j, which the 10x
#:   root weight had made 1000:1), one run each on 4 s of Bandai walk: MPJPE-G 208.6 -> 98.9 mm with
#:   the guard alone, -> 120.6 with w_joint alone, -> 37.0 with both (82.4 with seed 1); the body no
#:   longer falls 0.4 m behind and turns 145 degrees mid-clip. On CMU 02_01 the guard alone changed
#:   nothing (37.7) and both gave 46.7; on Bandai run both gave 72.6 (README, Accuracy). Guard rounds
#:   are plain local searches: perturbed basin-hopping rounds never ended below the best point.
#:   Not kept (Bandai walk, both on): kd 40 (111.6), w_smooth 1.0 (99.4), 21-frame windows with
#:   10 frames of look-ahead (60.6).
#: - L_rv from frame differences of the simulated root (losses.root_velocity_loss) and then
#:   w_landmark 100 (L_p, world landmark positions: root orientation is 1 of 17 rotations in the
#:   unsquared L_j, so a 30 degree lean of the trunk cost almost nothing; on 2 s of Bandai run the
#:   trunk leaned 30 degrees off the mocap), one run each on 1.83 s CMU walk / 2 s Bandai run / 2 s
#:   Bandai walk: MPJPE-G 43.2 / 87.6 / 53.5 -> 27.6 / 34.7 / 39.6 -> 26.1 / 25.0 / 32.5 mm; TV
#:   0.353 / 0.435 / 0.350 -> 0.409 / 0.431 / 0.295. (Before the L_rv change w_landmark 100 gave 42.2
#:   against 37.0 mm on 4 s of Bandai walk.)
#: - lookahead_s 0.133 (4 frames at 30 fps, 8 at 60; it was a count of 4 frames): Pose2Sim (60
#:   fps) cam01-04 MPJPE-G 433.0 / 365.6 / 270.3 / 268.7 -> 189.8 / 339.8 / 241.7 / 214.4 mm.
#: - target_lowpass 1 (one [1, 2, 1] / 4 pass over frames on the PD-target offsets): the searched
#:   targets jerked 4x as much as the kinematic rotations (median third difference 0.039 against
#:   0.010 rad on clean CMU 02_01), and the body's joints 2x; with the pass 0.014 and 1.2x. One run
#:   each, clean, CMU walk / Bandai walk / Bandai run: MPJPE-G 23.2 / 53.9 / 34.8 -> 18.4 / 38.9 /
#:   28.3 mm, TV 0.341 / 0.349 / 0.391 -> 0.280 / 0.328 / 0.447, foot skate 0.0 / 4.2 / 2.4 -> 0.0 /
#:   5.0 / 3.7 %. Two passes on CMU: 19.8 mm, TV 0.288. Noisy CMU seeds 0 / 1 / 2: MPJPE-G 41.4 /
#:   43.9 / 53.1 -> 40.5 / 47.4 / 56.0 mm, TV 0.696 / 0.616 / 0.706 -> 0.642 / 0.609 / 0.694, foot
#:   skate 5.5 / 3.6 / 1.8 -> 5.5 / 7.3 / 5.5 %. Then the whole target (kinematic rotation +
#:   offset) rather than the offset alone: the offsets that cancel a noisy track's per-frame jitter
#:   had been filtered away while the jitter stayed. Noisy seeds 3 / 4: 58.0 / 67.9 -> 47.5 / 49.7
#:   mm; with the start velocity's root line (pipeline.smoothed_qvel) too, noisy seeds 0 / 1 / 2:
#:   36.9 / 32.4 / 53.2 mm, foot skate 0.0 / 0.0 / 0.0 %; Pose2Sim cam01-04 136.2 / 324.3 / 214.5 /
#:   188.2 -> 189.4 / 279.3 / 316.2 / 203.7 mm (README, Accuracy).
#: - not a setting, but it moved every row: each joint's armature now follows kp and the step
#:   (sim.stable_armature; 0.091 kg m^2 here, 0.01 before, when the feet chattered on the floor).
#:   One run each, clean CMU walk / Bandai walk / Bandai run: MPJPE-G 25.4 / 26.7 / 20.9 -> 16.2 /
#:   12.1 / 16.0 mm, TV 0.234 / 0.340 / 0.396 -> 0.175 / 0.147 / 0.302 (at kp dt^2 / armature 0.5,
#:   the first try; 0.25 kept, docs/method.md); Pose2Sim cam01 189.4 -> 134.9 mm.
#: - not a setting either: a later window's first PD-target knot is its predecessor's target at the
#:   join, and L_v reads the two frames before the window (docs/method.md, Optimisation): the
#:   torque steps at the joins went from 46-104 N m (median) to 5-9, as inside the windows. One run
#:   each, clean CMU walk / Bandai walk / Bandai run: MPJPE-G 19.2 / 11.5 / 19.5 -> 19.1 / 12.9 /
#:   20.5 mm, TV 0.179 / 0.142 / 0.298 -> 0.163 / 0.143 / 0.297 (README, Accuracy). With it, w_jerk
#:   30 / 100 on Bandai walk: 12.2 / 16.8 mm, TV 0.127 / 0.110 (w_jerk 10: 12.9, 0.143; the
#:   kinematics' 0.105). w_jerk 30 on every row of the table (session 18): lower MPJPE-G and TV on
#:   all seven mocap rows (Bandai run's TV 0.297 -> 0.275, under the kinematics' 0.293), but Pose2Sim
#:   cam02 / cam04 138.7 / 146.7 -> 182.3 / 228.1 mm (cam04's body drifted 0.56 m off): not taken.
#: - not a setting: w_slide, w_smooth and w_jerk mean the same at any frame rate (their terms are
#:   stated at 30 fps, losses.rate_scale; at 60 fps they had counted 4, 16 and 64 times less). 30 fps
#:   runs are unchanged; Pose2Sim (60 fps) cam01-04 foot skate 1.0 / 3.0 / 4.0 / 5.1 -> 3.0 / 1.0 /
#:   0.0 / 3.0 %, MPJPE-G 136.3 / 138.7 / 139.0 / 146.7 -> 136.6 / 138.9 / 143.6 / 144.7 mm; held
#:   out, 4 s of Bandai walk at 60 fps (bench accuracy --fps 60): 13.9 -> 13.9 mm, TV 0.038 -> 0.023
#:   (kinematics 0.048) (docs/method.md, Losses).
#: - w_jerk 300 and w_landmark 300 (were 10 and 100), session 22. On clean Bandai walk the TV
#:   above the kinematics' (0.143 against 0.105) sat in the pelvis, trunk and arms (twice the
#:   kinematics' third differences, the legs level) and was vertical: 86 % of the excess in the 20
#:   frames around the foot strikes, where the body left the floor for ~50 ms between one foot's
#:   push-off and the other's landing. Not kept, that clip, one run each: a contact time constant
#:   of 30 ms (sim.build_spec's solref, a flag not kept; TV 0.159), kp 500 / kd 10 (0.145),
#:   w_landmark 300 alone (0.149, 11.7 mm), the kinematic root lowered onto the floor where both
#:   feet hovered within 2 cm (0.156); w_jerk 100 with w_landmark 300: 12.5 mm, TV 0.114. w_jerk 300 with w_landmark 300:
#:   13.9 mm, TV 0.100; Bandai run 23.5 mm, TV 0.213 (kinematics 0.293); Pose2Sim cam01 99.9 mm
#:   (kinematics 121.1), but cam04 218.4 mm (kinematics 157.6): its body walked 0.44 m ahead of the
#:   track, which the fall guard's searches did not bring back.
#: - w_root_vel 30 (was 10) with them: cam04 153.1 mm, Bandai walk 16.1 mm, TV 0.099. Then L_v
#:   over the reference spacing (losses.reference_lag; 60 fps only): Pose2Sim cam01-04 123.5 /
#:   134.1 / 141.7 / 138.8 mm, Bandai walk at 60 fps 48.3 -> 14.6 mm (README, Accuracy).
PRESETS: dict[str, Settings] = {
    "paper": Settings(),
    "fast": Settings(window_steps=101, sim_dt_s=0.005, basin_steps=2, iterations=15, kp=1000.0, kd=20.0,
                     w_root=100.0, w_joint=1.0, w_slide=1000.0, w_smooth=0.1, w_root_vel=30.0, w_jerk=300.0,
                     w_landmark=300.0, guard_root_m=0.05, guard_rounds=4, target_lowpass=1),
}
#: what `diffphy reconstruct`, the studio and the benches use unless told otherwise: the paper's
#: constants take hours per clip on a CPU, and on the clean accuracy bench "fast" was also the more
#: accurate (README, Accuracy)
DEFAULT_PRESET = "fast"


def settings_with(overrides: dict | None = None, preset: str = DEFAULT_PRESET, fps: float | None = None) -> Settings:
    """The preset's Settings with the given fields replaced; unknown names are ignored (a project
    saved by another version may hold fields this one lacks).

    A project saved before the look-ahead was a time holds `overlap_frames` (frames at the clip's
    rate); given the clip's fps it becomes the same look-ahead in seconds, unless `lookahead_s`
    is set too."""
    o = dict(overrides or {})
    if "overlap_frames" in o and "lookahead_s" not in o and fps:
        o["lookahead_s"] = float(o["overlap_frames"]) / float(fps)
    names = {f.name for f in dataclasses.fields(Settings)}
    return dataclasses.replace(PRESETS[preset], **{k: v for k, v in o.items() if k in names})
