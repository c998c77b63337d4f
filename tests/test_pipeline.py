"""End to end on a short clip of the built-in demo: optimisation lowers the loss and the physics
result skates and jitters less than its kinematic input."""
import dataclasses

import numpy as np
import pytest

from diffphy_core import kernel as kernel_mod
from diffphy_core import metrics, optimize, pipeline
from diffphy_core.errors import InputError


@pytest.fixture(scope="module")
def result(demo_setup, demo_estimates, tiny_settings, tiny_objective):
    seen = []
    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=tiny_settings,
                               setup=demo_setup, objective=tiny_objective, progress=seen.append)
    return res, seen


def test_loss_decreases_and_progress_streams(result):
    res, seen = result
    assert len(seen) > 5
    assert {p.window for p in seen} == set(range(seen[0].n_windows))
    w0 = [p.best_loss for p in seen if p.window == 0]
    assert w0[-1] < 0.9 * w0[0]
    assert all(p.qpos_frames is None or p.qpos_frames.shape == (res.n_frames, 71) for p in seen)


def test_physics_is_continuous_and_plausible(result, demo_estimates, demo_dir):
    from diffphy_core import estimates

    res, _ = result
    assert np.isfinite(res.qpos_frames).all()
    # one continuous simulation: per-step root positions never jump at the window joins
    step = np.linalg.norm(np.diff(res.qpos_steps[:, :3], axis=0), axis=1)
    assert step.max() < 0.02
    ref = estimates.load(demo_dir / "ground_truth.npz").slice(0, res.n_frames)
    rep = metrics.report(res, demo_estimates.slice(0, res.n_frames), ref)
    k, p = rep["kinematics"], rep["physics"]
    assert p["tv"] < k["tv"]
    assert p["foot_skate_pct"] <= k["foot_skate_pct"]
    assert p["penetration_mm"] < 10
    # kinetics: the ground carries the body on average
    fz = res.contact_force_n[:, :3, 2].sum(1).mean()
    assert 0.5 < fz / (res.body.mass_kg * 9.81) < 1.5


def test_cancel_keeps_best_so_far(demo_setup, demo_estimates, tiny_settings, tiny_objective):
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 4

    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=tiny_settings,
                               setup=demo_setup, objective=tiny_objective, cancel=cancel)
    assert res.settings["cancelled"]
    assert np.isfinite(res.qpos_frames).all()


def test_bad_frame_mask_shape_is_checked(demo_estimates):
    with pytest.raises(InputError):
        pipeline.prepare(demo_estimates, bad_frames=np.zeros(3, bool))


def test_estimator_joint_rotations_seed_the_retargeting(demo_dir):
    """The demo's ground truth carries the true joint rotations: given them, the kinematic track
    reproduces the true landmarks at least as well as without."""
    from diffphy_core import estimates

    gt = estimates.load(demo_dir / "ground_truth.npz").slice(0, 6)
    assert gt.joint_rotations is not None
    lm3, _, _ = gt.landmarks()
    without = pipeline.prepare(dataclasses.replace(gt, joint_rotations=None))
    with_rot = pipeline.prepare(gt)

    def err(s):
        cam = s.scene.camera_from_world
        pred = s.kin_landmarks_world @ cam[:3, :3].T + cam[:3, 3]
        return np.nanmean(np.linalg.norm(pred - lm3, axis=-1))

    assert err(with_rot) <= err(without) + 1e-6
    assert err(with_rot) < 0.03


# batched candidates (2 whole-clip points per call) are checked row by row against single evaluations,
# and run, in test_batched_rows_equal_single_evaluations_and_a_batched_run_descends; a third case
# here compiled a batched parallel objective of its own (111 s of the suite on the 2-core box)
@pytest.mark.parametrize("join,candidates", [("continuous", 1), ("soft", 1)])
def test_parallel_mode_batches_windows_and_replays_by_join(demo_setup, demo_estimates, tiny_settings,
                                                           tiny_objective, join, candidates):
    """The GPU path on the CPU: all windows in one batched objective, then replayed in order: continuous joins as one simulation, soft
    joins from each window's optimised start, with the jump the stitched per-step track shows at
    each join reported."""
    settings = dataclasses.replace(tiny_settings, mode="parallel", basin_steps=candidates, join=join,
                                   basin_candidates=candidates)
    seen = []
    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=settings,
                               setup=demo_setup, progress=seen.append)
    assert np.isfinite(res.qpos_frames).all()
    assert seen[-1].best_loss < 0.9 * seen[0].best_loss
    n = res.settings["steps_per_frame"]
    assert res.qpos_steps.shape[0] == (res.n_frames - 1) * n
    step = np.linalg.norm(np.diff(res.qpos_steps[:, :3], axis=0), axis=1)
    jumps_mm = res.settings["join_jumps_mm"]
    plan = optimize.plan_windows(demo_setup.n_frames, demo_setup.fps, settings)
    assert len(jumps_mm) == len(plan.starts) >= 2 and jumps_mm[0] == 0.0
    if join == "continuous":
        assert step.max() < 0.02 and max(jumps_mm) == 0.0  # one continuous simulation
    else:
        joins = [s * n - 1 for s in plan.starts[1:]]  # the step into each window's first state
        inside = np.delete(step, joins)
        assert inside.max() < 0.02
        # the track's displacement across each join is the reported jump plus at most one step's motion
        for k, i in enumerate(joins, start=1):
            assert abs(1e3 * step[i] - jumps_mm[k]) <= 1e3 * inside.max() + 0.1, (k, step[i], jumps_mm[k])
        assert max(jumps_mm) > 0.0  # the optimiser did move the later windows' starts


def test_batched_rows_equal_single_evaluations_and_a_batched_run_descends(demo_setup, demo_estimates,
                                                                         tiny_settings, tiny_objective):
    """The vmapped objective (the GPU's basin candidates and trial points) gives, row by row, the
    loss, gradient and frames of one evaluation at a time; a run with 2 candidates x 2 trial points
    per call does both local searches in one round and lowers the loss."""
    obj = tiny_objective
    plan = obj.plan
    args = optimize._window_args(demo_setup, plan, 0, demo_setup.kin_qpos_frames[0], demo_setup.kin_qvel_frames[0],
                                 True)
    X = np.random.default_rng(0).normal(0, 0.02, (4, obj.n_vars))
    f, g, qf = obj.value_and_grad_rows(X, args)
    for i in range(4):
        fi, gi, aux = obj.value_and_grad(X[i], args)
        assert abs(f[i] - fi) <= 1e-9 * abs(fi)
        np.testing.assert_allclose(g[i], gi, rtol=1e-7, atol=1e-9 * np.abs(gi).max())
        np.testing.assert_allclose(qf[i], np.asarray(aux[0]), atol=1e-9)
    settings = dataclasses.replace(tiny_settings, basin_steps=2, basin_candidates=2, line_search_trials=2,
                                   mode="sequential")
    seen = []
    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=settings,
                               setup=demo_setup, progress=seen.append)
    assert np.isfinite(res.qpos_frames).all()
    first = [p for p in seen if p.window == 0]
    assert first[-1].best_loss < 0.9 * first[0].best_loss
    assert {p.basin for p in seen} == {0}  # both searches in the first round
    assert max(p.iteration for p in first) > settings.iterations  # steps of both searches counted


class _Killed(Exception):
    pass


def test_resume_from_last_finished_window_equals_the_uninterrupted_run(result, demo_setup, demo_estimates,
                                                                        tiny_settings, tiny_objective, tmp_path):
    """A run killed in its second window, resumed from its checkpoint, ends exactly where the
    uninterrupted run ends; a checkpoint of other settings is refused."""
    from diffphy_core.optimize import Checkpoint

    full, _ = result
    est = demo_estimates.slice(0, demo_setup.n_frames)
    ckpt = tmp_path / "checkpoint.npz"

    def die_in_window_1(p):
        if p.window == 1 and p.iteration >= 1:
            raise _Killed()

    with pytest.raises(_Killed):
        pipeline.reconstruct(est, settings=tiny_settings, setup=demo_setup, objective=tiny_objective,
                             progress=die_in_window_1, checkpoint_path=ckpt)
    saved = Checkpoint.load(ckpt)
    assert saved.windows_done == 1
    evaluated = []
    res = pipeline.reconstruct(est, settings=tiny_settings, setup=demo_setup, objective=tiny_objective,
                               progress=evaluated.append, checkpoint_path=ckpt, resume=True)
    assert min(p.window for p in evaluated) == 1  # window 0 was not optimised again
    np.testing.assert_allclose(res.qpos_frames, full.qpos_frames, atol=1e-9)
    np.testing.assert_allclose(res.qpos_steps, full.qpos_steps, atol=1e-9)
    with pytest.raises(InputError, match="other inputs or settings"):
        pipeline.reconstruct(est, settings=dataclasses.replace(tiny_settings, seed=5), setup=demo_setup,
                             objective=tiny_objective, checkpoint_path=ckpt, resume=True)


class _NaNAfterFirstWindow:
    """The compiled objective, except that every window after the first simulates to NaN."""

    def __init__(self, obj):
        self._obj = obj

    def __getattr__(self, name):
        return getattr(self._obj, name)

    def _poison(self, args):
        return float(args.free_init) == 0.0  # free_init is 1 only in the first window

    def value_and_grad(self, x, args):
        f, g, aux = self._obj.value_and_grad(x, args)
        if self._poison(args):
            return float("nan"), np.full_like(g, np.nan), tuple(
                a if isinstance(a, dict) else np.full(np.shape(a), np.nan) for a in aux)
        return f, g, aux

    def value(self, x, args):
        f, aux = self._obj.value(x, args)
        if self._poison(args):
            return float("nan"), tuple(a if isinstance(a, dict) else np.full(np.shape(a), np.nan) for a in aux)
        return f, aux


def test_a_window_that_only_simulates_to_nan_stops_the_run_and_keeps_the_finished_windows(
        demo_setup, demo_estimates, tiny_settings, tiny_objective):
    from diffphy_core.optimize import plan_windows

    res = pipeline.reconstruct(demo_estimates.slice(0, demo_setup.n_frames), settings=tiny_settings,
                               setup=demo_setup, objective=_NaNAfterFirstWindow(tiny_objective))
    plan = plan_windows(demo_setup.n_frames, demo_setup.fps, tiny_settings)
    done = res.settings["frames_done"]
    assert done == plan.starts[1] + 1
    assert "non-finite" in res.settings["stopped"]
    assert np.isfinite(res.qpos_frames).all() and np.isfinite(res.qpos_steps).all()
    assert res.qpos_steps.shape[0] == plan.starts[1] * plan.steps_per_frame
    np.testing.assert_array_equal(res.qpos_frames[done:], pipeline._settle_initial_height(demo_setup).kin_qpos_frames[done:])


def test_soft_join_penalty_is_the_hand_computed_one(demo_setup, tiny_settings, tiny_objective):
    """The join penalty adds JOIN_POSE_WEIGHT |dq|^2 + JOIN_VEL_WEIGHT |dv|^2 of the initial-state
    offsets to the loss, only where join_weight is 1."""
    from diffphy_core import optimize

    obj, plan = tiny_objective, tiny_objective.plan
    rng = np.random.default_rng(3)
    x = np.zeros(obj.n_vars)
    x[obj.n_knot:] = 0.01 * rng.normal(size=108)
    q0, v0 = demo_setup.kin_qpos_frames[0], demo_setup.kin_qvel_frames[0]
    f_off, _ = obj.value(x, optimize._window_args(demo_setup, plan, 0, q0, v0, True, 0.0))
    f_on, _ = obj.value(x, optimize._window_args(demo_setup, plan, 0, q0, v0, True, 1.0))
    dq, dv = x[obj.n_knot: obj.n_knot + 54], x[obj.n_knot + 54:]
    want = optimize.JOIN_POSE_WEIGHT * dq @ dq + optimize.JOIN_VEL_WEIGHT * dv @ dv
    assert f_on - f_off == pytest.approx(want, rel=1e-9)


def test_soft_joins_free_later_windows_start_and_stay_near_the_join(demo_estimates, demo_setup, tiny_settings,
                                                                    tiny_objective):
    """join="soft": windows after the first optimise their initial state; the motion jumps at the
    join by no more than the penalty lets it (a few cm), and is finite."""
    est = demo_estimates.slice(0, 16)
    seen = []
    soft = dataclasses.replace(tiny_settings, join="soft", mode="sequential")
    res = pipeline.reconstruct(est, settings=soft, setup=demo_setup, objective=tiny_objective,
                               progress=seen.append)
    assert {p.window for p in seen} == set(range(len(res.settings["window_starts"])))
    assert np.all(np.isfinite(res.qpos_frames))
    starts = res.settings["window_starts"]
    assert len(starts) >= 2
    jumps = res.settings["join_jumps_mm"]
    assert len(jumps) == len(starts) and jumps[0] == 0.0 and all(j >= 0 for j in jumps[1:])
    cont = pipeline.reconstruct(est, settings=dataclasses.replace(soft, join="continuous"), setup=demo_setup,
                                objective=tiny_objective)
    assert cont.settings["join_jumps_mm"] == [0.0] * len(starts)
    step = np.linalg.norm(np.diff(res.qpos_frames[:, :3], axis=0), axis=1)  # root motion per frame, m
    for s in starts[1:]:
        assert step[s - 1] < 0.05, (s, step)  # the demo walks ~1 cm per frame; a jump of 5 cm would show
    with pytest.raises(InputError, match="unknown window join"):
        pipeline.reconstruct(est, settings=dataclasses.replace(soft, join="glue"), setup=demo_setup,
                             objective=tiny_objective)


def test_a_new_body_reuses_the_compiled_kernel_and_scores_as_if_compiled_for_it(demo_setup, tiny_settings,
                                                                               tiny_objective):
    """Body and camera numbers are arguments of the compiled window, not constants: a setup with
    another body gets the same kernel and the same program text (so the same persistent-cache
    entry), and its loss and gradient equal those of a kernel built for that body alone."""
    plan = tiny_objective.plan
    b = demo_setup.body
    other = dataclasses.replace(demo_setup, body=dataclasses.replace(
        b, offsets_m=b.offsets_m * 1.08, landmark_offsets_m=b.landmark_offsets_m * 1.08,
        capsule_fromto_m=b.capsule_fromto_m * 1.08, capsule_radius_m=b.capsule_radius_m * 0.9,
        body_mass_kg=b.body_mass_kg * 1.15))
    shared = optimize.WindowObjective(other, tiny_settings, plan)
    assert shared.kernel is tiny_objective.kernel
    args = optimize._window_args(other, plan, 0, other.kin_qpos_frames[0], other.kin_qvel_frames[0], True)
    x = np.random.default_rng(3).normal(0, 0.02, shared.n_vars)
    lowered = [shared.kernel.vg.lower(x, args, o.consts).as_text() for o in (tiny_objective, shared)]
    assert lowered[0] == lowered[1]
    f_shared, g_shared, _ = shared.value_and_grad(x, args)
    f_first, _, _ = tiny_objective.value_and_grad(x, args)
    kernels = list(kernel_mod._KERNELS)
    kernel_mod._KERNELS.clear()
    try:
        alone = optimize.WindowObjective(other, tiny_settings, plan)
        assert alone.kernel is not tiny_objective.kernel
        f_alone, g_alone, _ = alone.value_and_grad(x, args)
    finally:
        kernel_mod._KERNELS[:] = kernels
    assert abs(f_shared - f_first) > 1e-3 * abs(f_first)  # the body does change the loss
    assert abs(f_shared - f_alone) <= 1e-10 * abs(f_alone)
    np.testing.assert_allclose(g_shared, g_alone, rtol=1e-8, atol=1e-10 * np.abs(g_alone).max())


def test_pd_targets_are_the_whole_target_low_passed(demo_setup, tiny_settings, tiny_objective):
    """With target_lowpass passes, the PD targets that drive the body are the kinematic rotation
    plus the searched offset, filtered over frames by [1, 2, 1] / 4 (end frames repeated), then
    linearly interpolated to the steps: checked against scipy's rotation vectors and numpy's
    convolution, and against the offset-only filter, which differs on the demo's moving joints."""
    from scipy.spatial.transform import Rotation

    from diffphy_core import skeleton

    assert tiny_settings.target_lowpass == 1
    obj, plan = tiny_objective, tiny_objective.plan
    x = np.zeros(obj.n_vars)
    x[:obj.n_knot] = 0.05 * np.random.default_rng(5).normal(size=obj.n_knot)
    q0, v0 = demo_setup.kin_qpos_frames[0], demo_setup.kin_qvel_frames[0]
    _, aux = obj.value(x, optimize._window_args(demo_setup, plan, 0, q0, v0, True))
    u = np.asarray(aux[3])  # (S, 16, 3) rad
    wxyz = skeleton.split_qpos(demo_setup.kin_qpos_frames[: plan.frames + 1])[2]
    kin = Rotation.from_quat(wxyz[..., [1, 2, 3, 0]].reshape(-1, 4)).as_rotvec().reshape(wxyz.shape[:-1] + (3,))
    offsets = x[:obj.n_knot].reshape(kin.shape)

    def binomial(a):  # one pass over axis 0, ends repeated
        p = np.concatenate([a[:1], a, a[-1:]])
        return np.apply_along_axis(lambda c: np.convolve(c, [0.25, 0.5, 0.25], "valid"), 0, p)

    def steps(knots):
        n = plan.steps_per_frame
        s = np.arange(u.shape[0])
        a = (s % n / n)[:, None, None]
        return knots[s // n] * (1 - a) + knots[s // n + 1] * a

    whole, offset_only = steps(binomial(kin + offsets)), steps(kin + binomial(offsets))
    np.testing.assert_allclose(u, whole, atol=1e-9)
    assert np.abs(whole - offset_only).max() > 1e-3


class _CountingObjective:
    """A WindowObjective that counts the calls and the points that reach it."""

    def __init__(self, obj):
        self._obj, self.calls, self.points = obj, 0, 0

    def __getattr__(self, name):
        return getattr(self._obj, name)

    def value_and_grad(self, x, args):
        self.calls += 1
        self.points += 1
        return self._obj.value_and_grad(x, args)

    def value_and_grad_rows(self, X, args, with_aux=False):
        self.calls += 1
        self.points += len(X)
        return self._obj.value_and_grad_rows(X, args, with_aux)


def test_the_result_counts_the_searchs_points_and_calls(demo_setup, tiny_settings, tiny_objective):
    """settings["evaluations"] and ["objective_calls"] of a result are the points and calls that
    reached the objective, counted at the objective; with two basins and two trial steps batched
    (the batched test above's program), fewer calls than points."""
    from diffphy_core import optimize

    for s in (tiny_settings, dataclasses.replace(tiny_settings, basin_candidates=2, line_search_trials=2)):
        counted = _CountingObjective(tiny_objective)
        out = optimize.optimize(demo_setup, s, objective=counted)
        assert out.objective_calls == counted.calls > 0
        if s.basin_candidates == 2:
            # padded rows count as computed, not as evaluated points
            assert out.evaluations <= counted.points and out.objective_calls < out.evaluations
        else:
            assert out.evaluations == counted.points == counted.calls


def test_each_windows_seconds_and_calls_are_the_ones_it_spent(demo_setup, tiny_settings, tiny_objective):
    """window_work holds, per window, the calls that reached the objective between the end of the
    previous window and the end of this one, and seconds within that span, counted outside the
    optimiser (on_window after each window); window_work_line reads them back."""
    import time

    from diffphy_core import basin, optimize

    counted = _CountingObjective(tiny_objective)
    marks = [(time.time(), 0)]
    out = optimize.optimize(demo_setup, tiny_settings, objective=counted,
                            on_window=lambda ckpt: marks.append((time.time(), counted.calls)))
    assert [w for w, _, _ in out.window_work] == list(range(len(out.plan.starts))) and len(out.plan.starts) >= 2
    for (w, seconds, calls), (t_a, c_a), (t_b, c_b) in zip(out.window_work, marks, marks[1:]):
        assert calls == c_b - c_a > 0, w
        assert 0 < seconds <= t_b - t_a, w
    assert sum(c for _, _, c in out.window_work) == out.objective_calls
    rows = [{"window": w, "seconds": s, "calls": c} for w, s, c in out.window_work]
    line = basin.window_work_line({"window_work": rows, "guarded_windows": [1]})
    lo, hi = min(c for _, _, c in out.window_work), max(c for _, _, c in out.window_work)
    assert line.startswith(f"windows: {len(rows)} in ") and f"{lo}-{hi} calls each" in line
    assert line.endswith("fall guard: window 2 searched again")
    assert basin.window_work_line({"window_work": []}) == ""
