"""Issue 7, long runs and numerical faults, through the studio's own run path (the Reconstruct
button's handler, the worker thread, the main loop's tick), on a tiny clip (8 frames, 5 ms
steps, 2 windows of 5 frames, one BFGS iteration) so one run takes seconds after the compile.

- Faults: the compiled objective is wrapped so chosen evaluations return NaN/inf (loss, gradient
  and the rollout itself). No NaN may reach the streamed motion, the result, the project folder or
  an export; a run whose every evaluation is NaN stops with a message and loses nothing.
- Memory: 12 reconstructions in one studio; after warm-up the process RSS, the Python heap and the
  number of live results, tracks, threads and cached objectives stay flat.

Both share one compile (same body, scene and settings): run them in one pytest process.
"""
from __future__ import annotations

import csv
import gc
import json
import re
import threading
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from test_studio_app import make_clip  # pytest puts tests/ on sys.path

from diffphy_core import kernel as kernel_mod
from diffphy_core import optimize

pytestmark = pytest.mark.slow

#: 8 frames at 30 fps, 7 steps per frame, windows of 5 frames (35 steps) starting at 0 and 2
SETTINGS = dict(window_steps=35, lookahead_s=2 / 30, basin_steps=1, iterations=1, sim_dt_s=0.005)
RUN_TIMEOUT_S = 600
#: fault counts for the closing note (filled by the tests below)
FAULTS: dict[str, int] = {}


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    import viser

    from app import studio as studio_mod
    from diffphy_core.session import Session

    tmp = tmp_path_factory.mktemp("runs")
    clip = make_clip(tmp / "clip", T=8)
    session = Session.create(tmp / "proj", estimates_path=clip / "estimates.npz", video_path=clip / "video.mp4")
    session.set_settings(**SETTINGS)
    server = viser.ViserServer(host="127.0.0.1", port=8467, verbose=False)
    st = studio_mod.Studio(server, session, max_upload_bytes=1_000_000)
    st.tick()
    yield st
    st.worker.cancel()
    st.worker.join(30)
    server.stop()


def _run(st, timeout_s: float = RUN_TIMEOUT_S) -> None:
    """Press Reconstruct (the button's handler) and drive the main loop until the run ends."""
    st._start_run(SimpleNamespace(client=None))
    t0 = time.time()
    while st.worker.running and time.time() - t0 < timeout_s:
        st.tick()
        time.sleep(0.02)
    assert not st.worker.running, f"the run did not end in {timeout_s} s"
    st.worker.join()
    st.tick()


class FaultyObjective:
    """The real compiled objective with faults injected into chosen evaluations.

    `fault(i)` for the i-th evaluation (0-based) returns None (leave it), "nan" (the rollout blew
    up: loss, gradient and every simulated state NaN) or "inf_grad" (finite loss, infinite
    gradient entries)."""

    def __init__(self, real, fault):
        self.real, self.fault = real, fault
        self.n_vars, self.n_knot, self.layout = real.n_vars, real.n_knot, real.layout
        self.options, self.model = real.options, real.model
        self.evaluations = self.injected = 0
        self.points_finite: list[bool] = []  # was every point the optimiser asked about finite?

    def _poison(self, kind, f, g, aux):
        self.injected += 1
        if kind == "nan":
            qf, vf, terms, u, qb, vb = aux
            nan = lambda a: np.full(np.shape(a), np.nan)  # noqa: E731
            return np.nan, nan(g), (nan(qf), nan(vf), terms, nan(u), nan(qb), nan(vb))
        g = np.array(g)
        g[:: 7] = np.inf
        return f, g, aux

    def value_and_grad(self, x, args):
        self.points_finite.append(bool(np.all(np.isfinite(x))))
        f, g, aux = self.real.value_and_grad(x, args)
        kind = self.fault(self.evaluations)
        self.evaluations += 1
        return (f, g, aux) if kind is None else self._poison(kind, f, g, aux)

    def value(self, x, args):
        f, aux = self.real.value(x, args)
        kind = self.fault(self.evaluations)
        self.evaluations += 1
        if kind is None:
            return f, aux
        f, _, aux = self._poison(kind, f, np.zeros(self.n_vars), aux)
        return f, aux


@pytest.fixture
def inject(monkeypatch):
    """inject(fault) -> the FaultyObjective every reconstruction of the test will use."""
    real_cached = optimize.cached_objective
    made = {}

    def install(fault):
        def cached(setup, settings, plan):
            made["obj"] = FaultyObjective(real_cached(setup, settings, plan), fault)
            return made["obj"]

        monkeypatch.setattr(optimize, "cached_objective", cached)
        return made

    return install


def _streamed(st, monkeypatch) -> list:
    """Record every motion the worker streams to the view during this test's runs (the spy goes
    when the test ends: left in place it would itself be a leak the memory test finds)."""
    seen = []
    real = st._on_best

    def spy(qpos):
        seen.append(np.array(qpos))
        real(qpos)

    monkeypatch.setattr(st.worker, "_on_best", spy)
    return seen


def _finite_result(res) -> None:
    for name in ("qpos_frames", "qpos_steps", "qvel_steps", "landmarks_world", "joint_torques_nm",
                 "contact_force_n", "loss_history"):
        a = np.asarray(getattr(res, name))
        assert np.all(np.isfinite(a)), f"{name} holds NaN/inf"
    cop = np.asarray(res.contact_cop_m)  # NaN by definition where a group has no contact
    assert np.all(np.isfinite(cop) | np.isnan(cop).all(-1, keepdims=True))


def _glb_floats(path: Path) -> list[np.ndarray]:
    """Every FLOAT accessor of a .glb, read with the glTF 2.0 layout (independent of our writer)."""
    raw = path.read_bytes()
    assert raw[:4] == b"glTF"
    n_json = int.from_bytes(raw[12:16], "little")
    doc = json.loads(raw[20:20 + n_json])
    binary = raw[20 + n_json + 8:]
    n_comp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
    out = []
    for acc in doc["accessors"]:
        if acc["componentType"] != 5126:
            continue
        view = doc["bufferViews"][acc["bufferView"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        out.append(np.frombuffer(binary, np.float32, acc["count"] * n_comp[acc["type"]], start))
    return out


def _export_is_finite(res, out: Path) -> int:
    """Run every exporter; no written file may hold a NaN/inf number. Returns files checked."""
    from diffphy_core.export import EXPORTERS

    n = 0
    for fmt, fn in EXPORTERS.items():
        for p in map(Path, fn(res, out / f"motion.{fmt}", "physics", res.fps)):
            n += 1
            if p.suffix == ".npz":
                with np.load(p, allow_pickle=False) as z:
                    arrays = {k: z[k] for k in z.files}
                for k, a in arrays.items():
                    if a.dtype.kind == "f":  # a centre of pressure is NaN by definition without contact
                        ok = np.isfinite(a) | (np.isnan(a).all(-1, keepdims=True) if "cop" in k else False)
                        assert np.all(ok), (p, k)
            elif p.suffix == ".npy":
                a = np.load(p, allow_pickle=False)
                assert a.dtype.kind != "f" or np.all(np.isfinite(a)), p
            elif p.suffix == ".csv":
                rows = list(csv.reader(p.open()))
                for row in rows[1:]:
                    for col, v in zip(rows[0], row):
                        try:
                            x = float(v)
                        except ValueError:
                            continue
                        assert np.isfinite(x) or ("_cop_" in col and np.isnan(x)), (p, col, v)
            elif p.suffix == ".glb":
                assert all(np.all(np.isfinite(a)) for a in _glb_floats(p)), p
            else:
                text = p.read_text()
                assert not re.search(r"(?i)(?<![a-z])(nan|inf)(?![a-z])", text), p
    return n


def test_nan_rollouts_never_reach_the_motion_the_result_or_an_export(studio, inject, tmp_path, monkeypatch):
    st = studio
    made = inject(lambda i: "nan" if i % 2 == 1 else ("inf_grad" if i % 5 == 4 else None))
    seen = _streamed(st, monkeypatch)
    _run(st)
    obj = made["obj"]
    FAULTS["NaN/inf evaluations in a run that recovers"] = obj.injected
    assert obj.injected >= 2, obj.evaluations
    # each faulty step was rejected: the optimiser never stepped to a NaN/inf point, and went on
    # evaluating after the first fault (eval 1)
    assert all(obj.points_finite) and obj.evaluations >= 4, (obj.points_finite, obj.evaluations)
    assert st.ui.run.error is None, st.ui.run.error
    assert seen and all(np.all(np.isfinite(q)) for q in seen)  # what the browser was sent
    res = st.tracks.result
    _finite_result(res)
    assert np.isfinite(st.ui.run.best_loss)  # the loss shown is one of the finite evaluations
    from diffphy_core.result import ReconstructionResult

    _finite_result(ReconstructionResult.load(st.session.result_path))  # what a restart reloads
    assert _export_is_finite(res, tmp_path) >= 4


def test_a_run_that_is_nan_everywhere_stops_with_a_message_and_loses_nothing(studio, inject):
    st = studio
    if st.tracks.result is None:
        _run(st)  # a finished result that the failing run must not destroy
    kept, kept_bytes = st.tracks.result, st.session.result_path.read_bytes()
    made = inject(lambda i: "nan")
    _run(st)
    FAULTS["NaN evaluations in a run that cannot recover"] = made["obj"].injected
    msg = st.ui.run.error or ""
    assert "non-finite" in msg, msg  # what the user is told
    assert st.tracks.result is kept and st.session.result_path.read_bytes() == kept_bytes
    assert not st.worker.running and not st.panels.run.disabled  # the studio can run again
    _finite_result(st.tracks.result)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def _live(cls) -> int:
    return sum(1 for o in gc.get_objects() if type(o) is cls)


#: studio runs of the memory test: 3 of warm-up, 9 measured
N_RUNS = 12
#: bounds for the 9 runs after warm-up (why: see the test's docstring)
RSS_GROWTH_MB = 40.0
HEAP_GROWTH_MB = 0.1


def test_memory_stays_flat_over_12_reconstructions(studio):
    """12 runs, 3 of them warm-up (the first compiles; the allocator's pools and the caches of
    metrics, viser and NumPy fill in the next ones). Over the other 9:

    - process RSS grows < 40 MB. One recompiled objective (a cache that misses every run) costs
      far more than that (the first run's RSS jump, printed), so does keeping the XLA buffers of each
      run; 40 MB leaves room for allocator noise (0.1 MB over 5 runs when this was written).
    - the traced Python + NumPy heap grows < 0.1 MB from run 5 to run 12 (tracing starts at run 4:
      what was allocated before it and freed later is not subtracted, so run 4 is no baseline).
      Measured without a leak: 0.03 MB over runs 5-20. Keeping every result (0.09 MB each,
      printed) would add 0.6 MB over runs 5-12; keeping every streamed motion (4.5 kB, 6 per run)
      0.2 MB: a spy that did the latter grew it by 0.48 MB over runs 5-20. (20 runs took 118 s of
      the suite's 1617 s on a cold cache, over its 25 minutes.)
    - at most 2 live ReconstructionResults (the one shown, the previous one being replaced),
      no objective compiled after the first run (the cache holds what earlier tests in this process
      compiled too), 1 session listener, no leftover worker threads.
    """
    from app.state import Tracks
    from diffphy_core.result import ReconstructionResult

    st = studio
    gc.collect()
    rss0 = _rss_mb()
    rss, heap, times = [], [], []
    for i in range(N_RUNS):
        if i == 3:
            gc.collect()
            tracemalloc.start()
        t0 = time.time()
        _run(st)
        times.append(time.time() - t0)
        assert st.ui.run.error is None, st.ui.run.error
        if i == 0:
            objectives = set(kernel_mod._OBJECTIVES)
        gc.collect()
        rss.append(_rss_mb())
        heap.append(tracemalloc.get_traced_memory()[0] / 1e6 if tracemalloc.is_tracing() else np.nan)
    tracemalloc.stop()
    res = st.tracks.result
    result_mb = sum(np.asarray(getattr(res, k)).nbytes for k in (
        "qpos_frames", "qpos_steps", "qvel_steps", "landmarks_world", "kin_landmarks_world", "kin_qpos_frames",
        "joint_torques_nm", "contact_force_n", "contact_cop_m")) / 1e6
    print(f"\nmemory over {N_RUNS} studio reconstructions: RSS before {rss0:.0f} MB, after run 1 {rss[0]:.0f} MB, "
          f"after run 3 {rss[2]:.1f} MB, after run {N_RUNS} {rss[-1]:.1f} MB (growth {rss[-1] - rss[2]:+.1f} MB); "
          f"traced heap after run 5 {heap[4]:.2f} MB, after run {N_RUNS} {heap[-1]:.2f} MB "
          f"(growth {heap[-1] - heap[4]:+.3f} MB); one result {result_mb:.3f} MB; "
          f"run times {np.round(times, 1).tolist()} s")
    assert rss[-1] - rss[2] < RSS_GROWTH_MB, rss
    assert heap[-1] - heap[4] < HEAP_GROWTH_MB, heap
    assert _live(ReconstructionResult) <= 2
    assert _live(Tracks) <= 3  # shown + the streamed copy being replaced + the main loop's
    assert set(kernel_mod._OBJECTIVES) == objectives and len(st.session.listeners) == 1
    assert not [t for t in threading.enumerate() if t.name == "reconstruct" and t.is_alive()]
    print(f"live: results {_live(ReconstructionResult)}, tracks {_live(Tracks)}, "
          f"loss history {len(st.ui.run.loss_history)}, undo {len(st.session._undo)}")
    assert len(st.ui.run.loss_history) == st.ui.run.updates  # this run's history only
    assert len(st.session._undo) == 1  # the settings edit: results are not undo steps


def test_cancel_ends_a_real_run_within_a_second(studio):
    """Cancel in the middle of a long run (5 x 50 iterations; same compile as above): the worker
    ends within a second and keeps the best motion so far as the result."""
    st = studio
    st.session.set_settings(basin_steps=5, iterations=50)
    try:
        st._start_run(SimpleNamespace(client=None))
        t0 = time.time()
        while st.ui.run.updates < 2 and time.time() - t0 < RUN_TIMEOUT_S:  # evaluating, past the compile
            st.tick()
            time.sleep(0.02)
        assert st.worker.running and st.ui.run.window == 0, st.ui.run.message
        t_cancel = time.time()
        st.worker.cancel()
        while st.worker.running and time.time() - t_cancel < 30:
            time.sleep(0.01)
        took = time.time() - t_cancel
        st.worker.join()
        st.tick()
        print(f"\ncancel took {took:.2f} s")
        assert took < 1.0, took
        assert "cancelled" in st.ui.run.message and st.ui.run.cancelled
        # the partial result is the project's result only while no complete one exists; beside a
        # complete result (the runs above) it is kept in its own file and the complete one stays
        from app import studio as studio_mod
        from diffphy_core.result import ReconstructionResult

        shown = st.tracks.result
        partial = shown if studio_mod.is_partial(shown) else \
            ReconstructionResult.load(st.session.folder / studio_mod.PARTIAL_RESULT)
        assert partial.settings["cancelled"]
        _finite_result(partial)
        _finite_result(shown)
    finally:
        st.session.undo()


@pytest.fixture(scope="module", autouse=True)
def fault_summary():
    """Counts for the closing note, printed after the module's tests (pytest -s shows them)."""
    yield
    from test_reliability_inputs import distinct_bad_inputs

    print(f"\nfaults injected: {FAULTS}; distinct bad input files in the CLI/studio table: {distinct_bad_inputs()}")
