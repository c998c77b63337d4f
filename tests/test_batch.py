"""`diffphy batch`: finding clips, fingerprints and skips, failures and Ctrl-C in the driver (fast,
with a stand-in for the reconstruction); then real runs on tiny demo clips: `--workers 1` in one
process with Ray made unimportable, and a local Ray cluster of 2 workers (slow)."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY  # pytest puts tests/ on sys.path

from diffphy_core import batch, cli
from diffphy_core.optimize import Settings

ROOT = Path(__file__).resolve().parents[1]
TINY_FLAGS = ["--preset", "fast", "--window-steps", str(TINY["window_steps"]),
              "--lookahead-s", str(TINY["lookahead_s"]), "--basin-steps", "1", "--iterations", "2",
              "--sim-dt", str(TINY["sim_dt_s"]), "--mode", "sequential"]
NEEDED = {"clip", "frames", "wall_s", "status", "error", "physics.mpjpe_2d", "physics.foot_skate_pct",
          "physics.continuity_max_mm", "physics.fell", "kinematics.mpjpe_2d", "kinematics.tv"}


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Three 0.5 s demo clips (one with its video, one a stem-named file beside its .mp4) and a bad file."""
    from diffphy_core import synth

    root = tmp_path_factory.mktemp("clips")
    synth.demo.make_demo(root / "walk_a", seed=0, seconds=0.5)  # estimates.npz + video.mp4 + ground_truth.npz
    synth.demo.make_demo(root / "walk_b", seed=1, seconds=0.5, video=False)
    tmp = tmp_path_factory.mktemp("demo_c")
    synth.demo.make_demo(tmp, seed=2, seconds=0.5, video=False)
    (root / "more").mkdir()
    (tmp / "estimates.npz").rename(root / "more" / "walk_c.npz")
    (root / "more" / "broken.npz").write_bytes(b"not an npz at all")
    return root


def _summary(out: Path) -> list[dict]:
    with open(out / "summary.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------- fast: the driver alone
def test_find_clips_layouts_names_companions_and_lists(clips, tmp_path):
    found = {c.name: c for c in batch.find_clips(clips)}
    assert set(found) == {"walk_a", "walk_b", "more__walk_c", "more__broken"}  # no ground truth, no video
    assert found["walk_a"].video == clips / "walk_a" / "video.mp4"
    assert found["walk_a"].reference == clips / "walk_a" / "ground_truth.npz"
    assert found["walk_b"].video is None and found["more__walk_c"].reference is None
    # an output folder inside the input is not searched: its results are not clips
    inp = tmp_path / "in"
    for d in (inp / "a", inp / "out" / "x"):
        d.mkdir(parents=True)
        (d / "estimates.npz").write_bytes((clips / "walk_b" / "estimates.npz").read_bytes())
    assert [c.name for c in batch.find_clips(inp, inp / "out")] == ["a"]
    # a list file: relative paths from its folder, comments, a folder line, a missing file kept
    lst = tmp_path / "clips.txt"
    lst.write_text(f"# two clips\n{clips / 'walk_a' / 'estimates.npz'}\n\n{os.path.relpath(clips / 'more', tmp_path)}\n"
                   "missing.npz\n")
    names = [c.name for c in batch.find_clips(lst)]
    assert names == ["walk_a", "broken", "walk_c", "missing"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(batch.InputError, match="holds no estimates"):
        batch.find_clips(tmp_path / "empty")


def test_fingerprint_follows_inputs_settings_and_video(clips, tmp_path):
    c = batch.find_clips(clips / "walk_b" / "estimates.npz")[0]
    s = Settings(**TINY)
    fp = batch.fingerprint(c, s, None)
    assert fp == batch.fingerprint(c, Settings(**TINY), None)
    assert fp != batch.fingerprint(c, Settings(**dict(TINY, iterations=4)), None)
    assert fp != batch.fingerprint(c, s, 16)
    other = tmp_path / "estimates.npz"
    other.write_bytes(c.estimates.read_bytes() + b"\0")
    assert fp != batch.fingerprint(batch.Clip("walk_b", other), s, None)


class _FakeResult:
    def save(self, path):
        Path(path).write_bytes(b"result")


def _fake_run(interrupt_on=None, fail_on=None):
    def run(job):
        if job["name"] == interrupt_on:
            raise KeyboardInterrupt
        if job["name"] == fail_on:
            raise RuntimeError("solver exploded")
        rep = {"kinematics": {"tv": 1.0, "mpjpe_2d": 5.0}, "physics": {"tv": 0.5, "mpjpe_2d": 4.0, "fell": False,
                                                                       "continuity_max_mm": 0.0}}
        return {"result": _FakeResult(), "report": rep, "row": {"frames": job["est"].n_frames, "wall_s": 0.1}}

    return run


def test_failures_are_recorded_and_ctrl_c_keeps_finished_clips(clips, tmp_path, monkeypatch):
    out = tmp_path / "out"
    monkeypatch.setattr(batch, "run_clip", _fake_run(interrupt_on="walk_b", fail_on="more__walk_c"))
    with pytest.raises(KeyboardInterrupt):
        batch.run_batch(clips, out, Settings(**TINY))
    rows = {r["clip"]: r for r in _summary(out)}
    # sorted order: more__broken, more__walk_c, walk_a, walk_b (interrupted while it ran)
    assert rows["more__broken"]["status"] == "failed" and "broken.npz" in rows["more__broken"]["error"]
    assert rows["more__walk_c"]["status"] == "failed" and "solver exploded" in rows["more__walk_c"]["error"]
    assert rows["walk_a"]["status"] == "done" and (out / "walk_a" / "result.npz").read_bytes() == b"result"
    assert rows["walk_b"]["status"] == "interrupted" and not (out / "walk_b").exists()
    # the rerun skips the finished clip and runs the others
    monkeypatch.setattr(batch, "run_clip", _fake_run())
    rows = {r["clip"]: r for r in batch.run_batch(clips, out, Settings(**TINY))}
    assert [rows[k]["status"] for k in ("more__broken", "more__walk_c", "walk_a", "walk_b")] == \
        ["failed", "done", "skipped", "done"]
    assert rows["walk_a"]["physics.mpjpe_2d"] == 4.0  # a skipped clip keeps its metrics in the summary
    # new settings: nothing is current any more
    rows = batch.run_batch(clips, out, Settings(**dict(TINY, iterations=4)))
    assert sum(r["status"] == "skipped" for r in rows) == 0


def test_workers_without_ray_say_how_to_install(clips, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    monkeypatch.setattr(batch, "run_clip", _fake_run())
    with pytest.raises(batch.InputError, match=r"--workers needs Ray.*\[cluster\]"):
        batch.run_batch(clips, tmp_path / "o", Settings(**TINY), workers=2)


def test_compile_turn_one_worker_compiles_the_others_wait_then_nobody(tmp_path):
    import threading
    import time

    pytest.importorskip("fcntl")
    first, second = batch._CompileTurn(str(tmp_path), "k"), batch._CompileTurn(str(tmp_path), "k")
    first.acquire()
    t = threading.Thread(target=second.acquire)
    t.start()
    time.sleep(0.5)
    assert t.is_alive()  # waits while the first compiles
    first.release(compiled=True)
    t.join(5)
    assert not t.is_alive() and second.wait_s >= 0.4 and second._f is None  # found the marker: no turn kept
    later = batch._CompileTurn(str(tmp_path), "k")
    later.acquire()
    assert later.wait_s == 0 and later._f is None
    other = batch._CompileTurn(str(tmp_path), "other settings")  # another kernel takes its own turn
    other.acquire()
    assert other._f is not None
    other.release()


def test_blas_threads_limit_keeps_a_count_the_environment_chose():
    from diffphy_core import blas_threads

    assert blas_threads.limit(1, environ={"OMP_NUM_THREADS": "1"}) == []
    if not blas_threads.loaded_openblas():
        pytest.skip("no OpenBLAS mapped into this process")
    assert blas_threads.limit(1, environ={})  # numpy's OpenBLAS at least


# ---------------------------------------------------------------- slow: real reconstructions
def _cli(*args, block_ray=False):
    """The CLI in a fresh process: it writes the persistent JAX cache (this process doesn't,
    conftest), which the Ray workers of the next test then load."""
    pre = "import sys; sys.modules['ray'] = None; " if block_ray else "import sys; "
    code = pre + "from diffphy_core.cli import main; sys.exit(main(sys.argv[1:]))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)


@pytest.mark.slow
def test_in_process_batch_without_ray(clips, tmp_path):
    out = tmp_path / "out"
    p = _cli("batch", str(clips), "--out", str(out), "--workers", "1", *TINY_FLAGS, block_ray=True)
    assert p.returncode == 1, p.stderr  # 1: one clip failed
    assert "more__broken" in p.stderr and "3 done, 1 failed" in p.stdout
    rows = {r["clip"]: r for r in _summary(out)}
    assert NEEDED <= set(rows["walk_a"])
    assert {k: rows[k]["status"] for k in rows} == {"walk_a": "done", "walk_b": "done", "more__walk_c": "done",
                                                    "more__broken": "failed"}
    assert int(rows["walk_a"]["frames"]) >= 15 and rows["walk_a"]["physics.mpjpe_g"]  # the reference was used
    for k in ("walk_a", "walk_b", "more__walk_c"):
        assert (out / k / "result.npz").exists()
        assert "physics" in json.loads((out / k / "metrics.json").read_text())
    doc = json.loads((out / "summary.json").read_text())
    assert doc["counts"]["done"] == 3 and doc["settings"]["window_steps"] == TINY["window_steps"]


@pytest.mark.slow
def test_ray_batch_two_workers_rerun_skips(clips, tmp_path, capsys):
    pytest.importorskip("ray", reason="the cluster extra is not installed: pip install -e '.[cluster]'")
    out = tmp_path / "out"
    rc = cli.main(["batch", str(clips), "--out", str(out), "--workers", "2", *TINY_FLAGS])
    err = capsys.readouterr().err
    assert rc == 1 and "local Ray: 2 CPUs" in err
    rows = {r["clip"]: r for r in _summary(out)}
    done = [r for r in rows.values() if r["status"] == "done"]
    assert len(done) == 3 and rows["more__broken"]["status"] == "failed"
    assert "not a .npz" in rows["more__broken"]["error"]
    assert len({r["worker"] for r in done}) == 2  # two worker processes ran clips ...
    assert len({r["jax_cache"] for r in done}) == 1 and done[0]["jax_cache"]  # ... on one compile cache
    # the rerun: every finished clip is skipped (no cluster started), the bad file fails again
    rc = cli.main(["batch", str(clips), "--out", str(out), "--workers", "2", *TINY_FLAGS])
    assert rc == 1
    rows2 = {r["clip"]: r for r in _summary(out)}
    assert {k: r["status"] for k, r in rows2.items()} == {"walk_a": "skipped", "walk_b": "skipped",
                                                          "more__walk_c": "skipped", "more__broken": "failed"}
    assert rows2["walk_a"]["physics.mpjpe_2d"] == rows["walk_a"]["physics.mpjpe_2d"]
