"""`diffphy bench speed --json OUT`: simulation and gradient speed on whatever machine runs it.

Measured in one run on one body and window: the MuJoCo C floor (mj_step with the same PD law
computed in numpy), the MJX forward rollout, MJX loss + gradient of one window (the optimiser's real
objective, after compile), batched throughput (window-gradients per second) for several batch sizes,
compile times and peak memory. Ratios to the paper's 5 s per loss + gradient and to the C floor.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Sequence

import numpy as np

if TYPE_CHECKING:
    from ..clip_setup import Setup
    from ..sim import SimOptions
    from ..window_inputs import WindowArgs, WindowPlan

PAPER_LOSS_GRAD_S = 5.0

#: the CPU options `--lean` applies (sim.SimOptions fields): a cap of 12 contact points. On the idle
#: 2-core dev CPU the 957-step window's loss + gradient took 2.12 s against 3.45 s stock (1.63x, root
#: within 0.01 mm; README, Speed); under load earlier runs gave 1.07x and 0.72x. Not a default: MuJoCo
#: C ignores the cap, so the kinetics replay departs from MJX once more than 12 points touch.
LEAN = {"max_contacts": 12}


def _median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _with_sim_options(obj, options):
    """The WindowObjective of obj's setup, settings and plan under other simulation options.

    WindowObjective derives its SimOptions from Settings, which carries only the knobs a user picks
    per run (dtype, max_contacts); the others (remat_every, ls_iterations, solver_loop) are
    benchmark choices."""
    from ..optimize import WindowObjective

    return WindowObjective(obj.setup, obj.settings, obj.plan, options)


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(median wall s, median process CPU s) of fn over repeats calls: CPU time is the steadier
    figure on a shared machine, since waiting for a core is not counted."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def run_speed(window_steps: int = 960, sim_dt_s: float = 0.001, batches: Sequence[int] = (1, 8, 64, 256),
              repeats: int = 3,
              demo_seconds: float = 2.0, max_batch_s: float = 120.0, log: Callable[[str], None] = print,
              contact: str = "all",
              solver_iterations: int | None = None, single: bool = True, sim_overrides: dict | None = None,
              step_accuracy_dts: Iterable[float] = ()) -> dict:
    """single=False skips the C floor, MJX forward and one-window timings (batched throughput only).
    solver_iterations None: the Settings default.

    sim_overrides: SimOptions fields (dtype, remat_every, max_contacts, ...) for the measured
    objective. When given, the objective with the stock options of the same Settings is timed in
    the same run too ("baseline" in the JSON) and the before/after ratios are printed."""
    import jax
    import jax.numpy as jnp
    import mujoco

    from .. import pipeline, sim, synth
    from ..estimates import load
    from ..optimize import Settings, WindowObjective, _window_args, plan_windows
    from .accuracy import machine_string

    jax.config.update("jax_enable_x64", True)
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="diffphy-bench-"))
    synth.demo.make_demo(tmp, seed=0, seconds=demo_seconds)
    est = load(tmp / "estimates.npz")
    if solver_iterations is None:
        solver_iterations = Settings.solver_iterations
    settings = Settings(window_steps=window_steps, sim_dt_s=sim_dt_s, contact=contact,
                        solver_iterations=solver_iterations)
    setup = pipeline._settle_initial_height(pipeline.prepare(est))
    plan = plan_windows(setup.n_frames, setup.fps, settings)
    S = plan.frames * plan.steps_per_frame
    log(f"window: {plan.frames} frames x {plan.steps_per_frame} steps = {S} steps of {plan.dt_s * 1e3:.3f} ms")
    out = {"machine": machine_string(), "window_steps": S, "sim_dt_s": plan.dt_s, "contact": contact,
           "solver_iterations": solver_iterations, "compile_s": {}, "throughput": {}}

    t = time.perf_counter()
    obj = WindowObjective(setup, settings, plan)
    base = None
    if sim_overrides:
        import dataclasses

        base = obj
        obj = _with_sim_options(WindowObjective(setup, settings, plan),
                                dataclasses.replace(base.options, **sim_overrides))
    out["sim_options"] = dataclasses_asdict(obj.options)
    out["solver_loop"] = sim.resolve_solver_loop(obj.options.solver_loop)  # what "auto" became here
    out["remat_keep"] = sim.resolve_remat_keep(obj.options.remat_keep)
    args = _window_args(setup, plan, 0, setup.kin_qpos_frames[0], setup.kin_qvel_frames[0], True)
    x = np.zeros(obj.n_vars)
    targets = np.asarray(obj.value(x, args)[1][3])  # the per-step PD targets of this window
    out["compile_s"]["forward"] = time.perf_counter() - t

    # MuJoCo C floor: the same model, PD law and targets, stepped in C (numpy PD per step)
    m = obj.model
    d = mujoco.MjData(m)

    def c_roll():
        d.qpos[:], d.qvel[:] = args.base_q0, args.base_v0
        for u in targets:
            d.qfrc_applied[6:] = sim.pd_torque(d.qpos[7:].reshape(16, 4), u, settings.kp)
            mujoco.mj_step(m, d)

    if step_accuracy_dts:
        out["step_size_accuracy"] = step_size_accuracy(setup, plan, args, obj.options, step_accuracy_dts, log)
    if not single:
        return _batched(obj, args, out, batches, repeats, max_batch_s, log)
    out["mujoco_c_forward_s"] = _median_time(c_roll, repeats)
    log(f"MuJoCo C forward       {out['mujoco_c_forward_s']:.3f} s")

    q0, v0, u = jnp.asarray(args.base_q0), jnp.asarray(args.base_v0), jnp.asarray(targets)
    runs = [("", obj)] + ([("baseline", base)] if base is not None else [])
    rolls, qpos = {}, {}
    for tag, o in runs:
        rolls[tag] = o.simulate
        t = time.perf_counter()
        qpos[tag] = np.asarray(jax.block_until_ready(rolls[tag](q0, v0, u))[0])
        out["compile_s"]["mjx_forward" + (f"_{tag}" if tag else "")] = time.perf_counter() - t
        t = time.perf_counter()
        o.value_and_grad(x, args)
        out["compile_s"]["loss_grad" + (f"_{tag}" if tag else "")] = time.perf_counter() - t
    # interleaved rounds, so that both configurations see the same load from other jobs
    rec = {tag: {"fwd": [], "lg": []} for tag, _ in runs}
    for _ in range(repeats):
        for tag, o in runs:
            rec[tag]["fwd"].append(_timed(lambda tag=tag: jax.block_until_ready(rolls[tag](q0, v0, u)), 1))
            rec[tag]["lg"].append(_timed(lambda o=o: o.value_and_grad(x, args), 1))
    for tag, _ in runs:
        fw = np.median(np.array(rec[tag]["fwd"]), 0)
        lg = np.median(np.array(rec[tag]["lg"]), 0)
        vals = {"mjx_forward_s": float(fw[0]), "mjx_forward_cpu_s": float(fw[1]),
                "loss_grad_s": float(lg[0]), "loss_grad_cpu_s": float(lg[1])}
        if tag:
            out[tag] = vals
        else:
            out.update(vals)
        name = f"{tag or 'measured':>9}"
        log(f"{name} MJX forward         {fw[0]:.3f} s wall, {fw[1]:.3f} s CPU")
        log(f"{name} MJX loss + gradient {lg[0]:.3f} s wall, {lg[1]:.3f} s CPU  "
            f"({lg[0] / S * 1e3:.2f} ms per step; compile {out['compile_s']['loss_grad' + (f'_{tag}' if tag else '')]:.1f} s)")
    if base is not None:
        b = out["baseline"]
        out["speedup_loss_grad"] = b["loss_grad_s"] / out["loss_grad_s"]
        out["speedup_loss_grad_cpu"] = b["loss_grad_cpu_s"] / out["loss_grad_cpu_s"]
        out["speedup_mjx_forward"] = b["mjx_forward_s"] / out["mjx_forward_s"]
        # same targets and initial state: how far the lean rollout drifts from the stock one
        out["max_root_pos_diff_vs_baseline_m"] = float(np.abs(qpos[""][:, :3] - qpos["baseline"][:, :3]).max())
        log(f"before/after on this machine: loss + gradient {out['speedup_loss_grad']:.2f}x faster wall, "
            f"{out['speedup_loss_grad_cpu']:.2f}x CPU; forward {out['speedup_mjx_forward']:.2f}x; root position "
            f"within {out['max_root_pos_diff_vs_baseline_m'] * 1e3:.2f} mm of the stock rollout over the window")

    _batched(obj, args, out, batches, repeats, max_batch_s, log)
    out["ratio_paper_loss_grad"] = PAPER_LOSS_GRAD_S / out["loss_grad_s"]
    out["ratio_loss_grad_to_c_forward"] = out["loss_grad_s"] / out["mujoco_c_forward_s"]
    out["ratio_mjx_forward_to_c_forward"] = out["mjx_forward_s"] / out["mujoco_c_forward_s"]
    best = max((v for v in out["throughput"].values() if v), default=None)
    log(f"paper: {PAPER_LOSS_GRAD_S:.1f} s per loss+gradient -> this machine is {out['ratio_paper_loss_grad']:.1f}x faster "
        f"for one window" + (f", {best * PAPER_LOSS_GRAD_S:.0f}x batched" if best else ""))
    log(f"C floor: MJX forward {out['ratio_mjx_forward_to_c_forward']:.1f}x, loss+gradient "
        f"{out['ratio_loss_grad_to_c_forward']:.1f}x the C forward rollout; peak RSS {out['peak_rss_mb']:.0f} MB")
    return out


def _batched(obj, args, out, batches, repeats, max_batch_s, log) -> dict:
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    for B in batches:
        X = jnp.asarray(0.01 * rng.normal(size=(B, obj.n_vars)))
        bargs = jax.tree_util.tree_map(lambda a, B=B: jnp.broadcast_to(jnp.asarray(a), (B,) + np.shape(a)), args)
        try:
            t = time.perf_counter()
            jax.block_until_ready(obj.batched_value_and_grad(X, bargs))
            c = time.perf_counter() - t
            dt = _median_time(lambda X=X, bargs=bargs: jax.block_until_ready(obj.batched_value_and_grad(X, bargs)),
                              max(1, repeats - 1))
        except Exception as e:  # out of memory at large batches: record and stop growing
            log(f"batch {B}: failed ({type(e).__name__}: {str(e)[:120]})")
            out["throughput"][str(B)] = None
            break
        out["compile_s"][f"batch_{B}"] = c
        out["throughput"][str(B)] = B / dt
        log(f"batch {B:4d}: {dt:.3f} s per batch, {B / dt:8.1f} window-gradients/s (compile {c:.1f} s)")
        if dt > max_batch_s:
            break
    out["peak_rss_mb"] = _peak_rss_mb()
    return out


def step_size_accuracy(setup: Setup, plan: WindowPlan, args: WindowArgs, options: SimOptions, dts_s: Iterable[float],
                       log: Callable[[str], None] = print) -> dict:
    """Tracking accuracy of coarser steps: the window's kinematic PD targets (knots at the frames,
    interpolated to the steps) rolled out from the same state at each step size, against the
    rollout at the plan's own step. Returns dt (ms, as a string) -> max root position error (m)
    and max joint rotation error (rad) over the window's frames."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from .. import quat, sim

    fps = 1.0 / (plan.dt_s * plan.steps_per_frame)
    F = plan.frames
    knots = quat.log(np.asarray(setup.kin_qpos_frames[: F + 1, 7:]).reshape(F + 1, 16, 4))
    q0, v0 = jnp.asarray(args.base_q0), jnp.asarray(args.base_v0)

    def frames_at(n):
        opts = dataclasses.replace(options, dt_s=1.0 / (fps * n))
        roll = sim.MjxRollout(sim.build_model(setup.body, setup.scene, opts), opts)
        qp, _ = jax.jit(roll.rollout)(q0, v0, jnp.asarray(sim.interpolate_knots(knots, n)))
        return np.asarray(qp)[n - 1:: n]

    ref = frames_at(plan.steps_per_frame)
    out = {}
    for dt in dts_s:
        n = max(1, int(round(1.0 / (fps * dt))))
        q = frames_at(n)
        root = float(np.abs(q[:, :3] - ref[:, :3]).max())
        ang = float(quat.geodesic(q[:, 3:].reshape(F, 17, 4), ref[:, 3:].reshape(F, 17, 4)).max())
        out[f"{1e3 / (fps * n):.3f}"] = {"max_root_pos_err_m": root, "max_rotation_err_rad": ang}
        log(f"step {1e3 / (fps * n):.2f} ms ({F * n} steps): root within {root * 1e3:.1f} mm, rotations within "
            f"{np.degrees(ang):.1f} deg of the {plan.dt_s * 1e3:.2f} ms rollout of the same PD targets")
    return out


def dataclasses_asdict(options: SimOptions) -> dict:
    import dataclasses

    return dataclasses.asdict(options)


def register(bsub: argparse._SubParsersAction) -> None:
    p = bsub.add_parser("speed", help="MuJoCo C floor, MJX forward, loss+gradient, batched throughput")
    p.add_argument("--window-steps", type=int, default=960)
    p.add_argument("--sim-dt", type=float, default=0.001, help="simulation step, seconds")
    p.add_argument("--batches", default="1,8,64,256", help="comma-separated batch sizes")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--contact", choices=("all", "lower", "feet"), default="all", help="capsules that collide")
    p.add_argument("--solver-iterations", type=int, help="contact solver iterations per step, at most (default: the reconstruction settings' default)")
    g = p.add_argument_group("MJX speed options (sim.SimOptions); any of them also times the stock "
                             "options in the same run and prints the before/after ratio")
    g.add_argument("--dtype", choices=("float64", "float32"), help="precision of the rollout")
    g.add_argument("--remat-every", type=int, help="steps per jax.checkpoint block (0: none)")
    g.add_argument("--max-contacts", type=int, help="deepest contact points MJX keeps per step (0: all)")
    g.add_argument("--ls-iterations", type=int, help="line-search trips per solver iteration")
    g.add_argument("--solver-loop", choices=("auto", "cond", "select", "while"),
                   help="solver loops: cond (branch), select (branch-free), while (stops at convergence; the GPU "
                        "default), auto")
    g.add_argument("--remat-keep", choices=("auto", "none", "solution"),
                   help="what the checkpoints keep: none (recompute all), solution (the contact solver's result; "
                        "the GPU default), auto")
    g.add_argument("--solver-gradient", choices=("unrolled", "implicit"),
                   help="reverse mode through the solver: unrolled trips, or implicit (one solve at the solution)")
    g.add_argument("--lean", action="store_true",
                   help="the recommended CPU set: " + ", ".join(f"{k}={v}" for k, v in LEAN.items()))
    p.add_argument("--step-accuracy", default="", metavar="DTS",
                   help="comma-separated coarser steps (s), e.g. 0.002,0.005: tracking error of each vs --sim-dt")
    p.add_argument("--json", type=Path)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    batches = tuple(int(b) for b in args.batches.split(",") if b)
    over = dict(LEAN) if args.lean else {}
    for k in ("dtype", "remat_every", "max_contacts", "ls_iterations", "solver_loop", "remat_keep", "solver_gradient"):
        if getattr(args, k) is not None:
            over[k] = getattr(args, k)
    out = run_speed(args.window_steps, args.sim_dt, batches, args.repeats, log=lambda s: print(s, flush=True),
                    contact=args.contact, solver_iterations=args.solver_iterations, sim_overrides=over or None,
                    step_accuracy_dts=tuple(float(v) for v in args.step_accuracy.split(",") if v))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
