"""`diffphy estimate`'s MediaPipe environment and worker subprocess.

The fast tests point DIFFPHY_ESTIMATOR_ENV at a folder whose `bin/python` is a stand-in script:
it answers like mediapipe_worker.py (progress lines, an .npz of known geometry) or like a failing
worker or pip, so the protocol, the progress bar and the error messages are covered without
MediaPipe. The slow test makes (or reuses) the real environment and runs MediaPipe on the shared
Pose2Sim clip, checked against the reference landmarks made with the same release."""
from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_data_or_skip

from diffphy_core import cli, estimates, video
from diffphy_core.errors import InputError
from diffphy_core.importers import mediapipe_env, mediapipe_video

W, H = 64, 48

#: answers like mediapipe_worker.py: a hip-centred body 3 m in front of a camera with the default
#: intrinsics (f = max(W, H), image centre), so the conversion has a known translation to find
FAKE_WORKER = """
import sys
import numpy as np
args = sys.argv[1:]
if args[:1] == ["-c"]:
    print("0.10.21 1.26.4")
    sys.exit(0)
video, out, T = args[1], args[2], int(args[args.index("--frames") + 1])
print("loading the model", flush=True)  # not protocol: must be ignored
sys.stderr.write("W0000 some MediaPipe log line\\n")
rng = np.random.default_rng(0)
rel = rng.uniform([-0.2, -0.9, -0.15], [0.2, 0.8, 0.15], size=(T, 33, 3))
f = max({W}, {H})
p = rel + [0.0, 0.0, 3.0]
uv = np.stack([f * p[..., 0] / p[..., 2] + {W} / 2, f * p[..., 1] / p[..., 2] + {H} / 2], -1)
vis = np.full((T, 33, 1), 0.9)
kp = np.concatenate([uv, np.zeros((T, 33, 1)), vis], -1)
wl = np.concatenate([rel, vis], -1)
for i in range(T):
    print("progress", i + 1, T, flush=True)
np.savez(out, keypoints_2d_px=kp, world_landmarks_3d_m=wl, video_fps=10.0, width={W}, height={H}, n_decoded=T)
print("done", out, flush=True)
""".format(W=W, H=H)


def _fake_env(root: Path, body: str, ready: bool = True) -> Path:
    """An environment folder whose python runs `body` (with this interpreter) instead of Python."""
    d = root / "fake-env"
    py = mediapipe_env.env_python(d)
    py.parent.mkdir(parents=True)
    py.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
    py.chmod(py.stat().st_mode | stat.S_IXUSR)
    if ready:
        (d / mediapipe_env.MARKER).write_text("{}")
    return d


@pytest.fixture
def clip(tmp_path) -> Path:
    p = tmp_path / "clip.mp4"
    video.write_video(p, [np.full((H, W, 3), 100, np.uint8)] * 3, 10)
    return p


@pytest.mark.skipif(os.name == "nt", reason="the stand-in python is a #! script")
def test_worker_protocol_progress_and_conversion(tmp_path, clip, monkeypatch):
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(_fake_env(tmp_path, FAKE_WORKER)))
    seen = []
    est = mediapipe_video.estimate_video(clip, progress=lambda a, b: seen.append((a, b)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    estimates.validate(est)
    assert est.n_frames == 3 and est.image_size == (W, H) and est.convention == "blazepose33"
    assert est.fps == pytest.approx(10.0)
    # the translation solved from 2D + world landmarks puts the hips back 3 m in front of the camera
    assert np.nanmean(est.joints_3d[..., 2]) == pytest.approx(3.0, abs=0.1)


@pytest.mark.skipif(os.name == "nt", reason="the stand-in python is a #! script")
def test_cli_estimate_shows_progress_and_writes_estimates(tmp_path, clip, monkeypatch, capsys):
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(_fake_env(tmp_path, FAKE_WORKER)))
    out = tmp_path / "est.npz"
    assert cli.main(["estimate", str(clip), "--out", str(out), "--max-frames", "2"]) == 0
    cap = capsys.readouterr()
    assert "2/2 frames" in cap.err and "wrote" in cap.out
    assert estimates.load(out).n_frames == 2
    assert cli.main(["estimate", str(clip)]) == 2  # no --out: says what to pass
    assert "--out" in capsys.readouterr().err


@pytest.mark.skipif(os.name == "nt", reason="the stand-in python is a #! script")
def test_worker_failures_are_explained(tmp_path, clip, monkeypatch):
    d = _fake_env(tmp_path / "a", 'import sys\nprint("error cannot open the video", flush=True)\nsys.exit(4)\n')
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(d))
    with pytest.raises(InputError, match=r"worker failed \(exit code 4\): cannot open the video") as e:
        mediapipe_video.estimate_video(clip)
    assert "diffphy estimate --setup" in str(e.value) and e.value.path == str(clip)
    # a crash without a protocol line: the end of its stderr is the explanation
    d = _fake_env(tmp_path / "b", 'raise RuntimeError("boom in the graph")\n')
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(d))
    with pytest.raises(InputError, match=r"(?s)exit code 1\).*RuntimeError: boom in the graph"):
        mediapipe_video.estimate_video(clip)
    # exit code 0 but no `done`: still a failure, not a missing-file traceback
    d = _fake_env(tmp_path / "c", 'print("progress 1 3")\n')
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(d))
    with pytest.raises(InputError, match=r"worker failed \(exit code 0\)"):
        mediapipe_video.estimate_video(clip)


@pytest.mark.skipif(os.name == "nt", reason="the stand-in python is a #! script")
def test_env_setup_failure_shows_pip_tail_and_what_to_do(tmp_path, monkeypatch):
    pip_fails = """
    import sys
    print("Collecting mediapipe==0.10.21")
    print("ERROR: Could not find a version that satisfies the requirement mediapipe==0.10.21")
    sys.exit(1)
    """
    d = _fake_env(tmp_path, pip_fails, ready=False)  # a venv without the marker: pip completes it
    assert not mediapipe_env.is_ready(d)
    logged = []
    with pytest.raises(InputError, match="Could not find a version") as e:
        mediapipe_env.ensure(d, log=logged.append)
    msg = str(e.value)
    assert "exit code 1" in msg and "diffphy estimate --setup" in msg and mediapipe_env.ENV_VAR in msg
    assert (d / "setup.log").exists() and str(d / "setup.log") in msg
    assert not mediapipe_env.is_ready(d) and any("pip: Collecting" in m for m in logged)
    # a working pip and import check mark the environment ready; the next call does not run pip
    ok = 'import sys\nprint("0.10.21 1.26.4" if sys.argv[1:2] == ["-c"] else "Successfully installed mediapipe")\n'
    mediapipe_env.env_python(d).write_text(f"#!{sys.executable}\n" + ok)
    assert mediapipe_env.ensure(d, log=None) == mediapipe_env.env_python(d)
    assert mediapipe_env.is_ready(d)


def test_env_dir_follows_the_variable(monkeypatch, tmp_path):
    monkeypatch.setenv(mediapipe_env.ENV_VAR, str(tmp_path / "mp"))
    assert mediapipe_env.env_dir() == tmp_path / "mp"
    monkeypatch.delenv(mediapipe_env.ENV_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert mediapipe_env.env_dir() == tmp_path / "cache" / "diffphy" / "mediapipe-0.10.21"


def _index_reachable() -> bool:
    r = subprocess.run([sys.executable, "-m", "pip", "index", "versions", "mediapipe"],
                       capture_output=True, text=True, timeout=120)
    return r.returncode == 0 and mediapipe_env.MEDIAPIPE_VERSION in r.stdout


@pytest.mark.slow
@pytest.mark.shared
def test_real_mediapipe_matches_the_reference_landmarks():
    data = shared_data_or_skip()
    src = data / "video" / "pose2sim_singleperson_cam01.mp4"
    ref_path = data / "keypoints" / "pose2sim_singleperson_cam01_mediapipe_pose.npz"
    if not (src.exists() and ref_path.exists()):
        pytest.skip(f"shared data absent: {src} or {ref_path}")
    if not mediapipe_env.is_ready() and not _index_reachable():
        pytest.skip(f"the MediaPipe environment {mediapipe_env.env_dir()} does not exist and no package index "
                    "answers (offline): it cannot be created here")
    mediapipe_env.ensure()  # the default environment, reused across runs (made once: ~250 MB)
    n = 6
    raw = mediapipe_env.run_worker(src, n)
    ref = np.load(ref_path)
    assert int(raw["n_decoded"]) == n and raw["keypoints_2d_px"].shape == (n, 33, 4)
    d = np.linalg.norm(raw["keypoints_2d_px"][..., :2] - ref["keypoints_2d_px"][:n, :, :2], axis=-1)
    # the same release, model and decoder: equal up to the reference's float32 rounding
    assert np.nanmax(d) < 0.01
    est = mediapipe_video.estimate_video(src, max_frames=n)
    assert est.n_frames == n and est.image_size == (1080, 1920)
    np.testing.assert_allclose(est.keypoints_2d, mediapipe_video.load_mediapipe_npz(ref_path).keypoints_2d[:n],
                               atol=0.01)
