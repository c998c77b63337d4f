"""MediaPipe's own Python environment, made on first use, and the subprocess that runs it.

mediapipe 0.10.21 (the last release with `mediapipe.solutions.pose` and its models inside the
wheel) requires numpy<2, and jax 0.10.2 requires numpy>=2, so one `pip install` can never hold both
(ResolutionImpossible). The releases after it (0.10.30 ... 1.4.0) accept numpy 2 but no longer ship
`solutions.pose` nor its models: their PoseLandmarker needs a model file downloaded separately.
So MediaPipe lives in a venv of its own, by default ~/.cache/diffphy/mediapipe-0.10.21
(DIFFPHY_ESTIMATOR_ENV overrides it), and mediapipe_worker.py runs there as a subprocess that writes
the raw arrays to an .npz; the conversion stays in this process (mediapipe_video.from_mediapipe_arrays).

Creating the environment downloads about 250 MB from the package index once (1 GB on disk);
afterwards estimating needs no network (the pose models are in the wheel). A finished environment
holds MARKER; one without it (an interrupted install, or a venv the user made) is completed by pip
on the next use.
"""
from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from ..errors import InputError

MEDIAPIPE_VERSION = "0.10.21"
# The caps stop pip's backtracking: mediapipe depends on jax, jaxlib and opencv-contrib-python without
# bounds, and their newer releases need numpy>=2, so unbounded pip downloaded a dozen ~80 MB
# jaxlib/opencv wheels (1.5 GB) before settling on jax 0.7.1 and opencv-contrib-python 4.11.0.86.
REQUIREMENTS = (f"mediapipe=={MEDIAPIPE_VERSION}", "numpy<2", "jax<0.7.2", "jaxlib<0.7.2", "opencv-contrib-python<4.12")
ENV_VAR = "DIFFPHY_ESTIMATOR_ENV"
MARKER = "diffphy-estimator.json"
SETUP_COMMAND = "diffphy estimate --setup"
WORKER = Path(__file__).with_name("mediapipe_worker.py")
#: what the environment must import before it is marked ready
_CHECK = "import numpy, cv2; import mediapipe as mp; mp.solutions.pose.Pose; print(mp.__version__, numpy.__version__)"
_TAIL_LINES = 15


def default_dir() -> Path:
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "diffphy" / f"mediapipe-{MEDIAPIPE_VERSION}"


def env_dir() -> Path:
    v = os.environ.get(ENV_VAR)
    return Path(v).expanduser() if v else default_dir()


def env_python(d: Path) -> Path:
    return d / "Scripts" / "python.exe" if os.name == "nt" else d / "bin" / "python"


def is_ready(d: Path | None = None) -> bool:
    d = env_dir() if d is None else Path(d)
    return (d / MARKER).is_file() and env_python(d).exists()


def _child_env() -> dict:
    """The environment for the venv's processes: without the variables that would let this
    process's packages (numpy 2) shadow the venv's own, or make pip refuse a venv install."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PIP_USER")}
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("GLOG_minloglevel", "2")
    env.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    return env


def _tail(text: str, n: int = _TAIL_LINES) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return "\n    ".join(lines[-n:]) if lines else "(no output)"


def _stderr_log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@contextlib.contextmanager
def _lock(d: Path):
    """Two estimates started at once would otherwise both run pip into the same venv."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory lock; a concurrent first use is the user's race
        yield
        return
    with open(d.parent / f".{d.name}.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _fix(d: Path) -> str:
    return (f"check that pip reaches the package index (a proxy: HTTPS_PROXY; a mirror: PIP_INDEX_URL), then run "
            f"`{SETUP_COMMAND}`. mediapipe {MEDIAPIPE_VERSION} has wheels for CPython 3.9-3.12 only (this is "
            f"{sys.version_info.major}.{sys.version_info.minor}); with another Python, make a venv with one of "
            f"those, install {' '.join(repr(r) for r in REQUIREMENTS)} in it and set {ENV_VAR} to its folder. "
            f"Delete {d} to start over.")


def _pip_install(py: Path, d: Path, log: Callable[[str], None]) -> None:
    cmd = [str(py), "-m", "pip", "install", "--disable-pip-version-check", *REQUIREMENTS]
    log_path = d / "setup.log"
    log(f"installing {' '.join(REQUIREMENTS)} into {d} (once: about 250 MB to download, 1 GB on disk) ...")
    t0 = time.monotonic()
    with open(log_path, "w") as logf:
        logf.write("$ " + " ".join(cmd) + "\n")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_child_env())
        out = []
        for line in proc.stdout:
            logf.write(line)
            out.append(line)
            if line.strip().startswith(("Collecting", "Downloading", "Installing", "Successfully")):
                log(f"  pip: {line.strip()[:110]}")
        rc = proc.wait()
    if rc != 0:
        raise InputError(d, f"pip could not install {' '.join(REQUIREMENTS)} (exit code {rc}); its last lines:\n    "
                            f"{_tail(''.join(out))}\n  (full log: {log_path}).", _fix(d), "mediapipe")
    log(f"  installed in {time.monotonic() - t0:.0f} s")


def ensure(d: Path | None = None, log: Callable[[str], None] | None = _stderr_log, repair: bool = False) -> Path:
    """The Python of a ready MediaPipe environment, creating or completing it when needed;
    repair=True runs pip and the import check again on a ready one (`diffphy estimate --setup`)."""
    d = env_dir() if d is None else Path(d)
    log = log or (lambda _msg: None)
    py = env_python(d)
    if is_ready(d) and not repair:
        return py
    d.parent.mkdir(parents=True, exist_ok=True)
    with _lock(d):
        if is_ready(d) and not repair:  # made by another process while this one waited
            return py
        if not py.exists():
            log(f"creating the MediaPipe environment {d} (first use of `diffphy estimate`) ...")
            r = subprocess.run([sys.executable, "-m", "venv", str(d)], capture_output=True, text=True, env=_child_env())
            if r.returncode != 0 or not py.exists():
                raise InputError(d, f"`{sys.executable} -m venv {d}` failed (exit code {r.returncode}):\n    "
                                    f"{_tail(r.stdout + r.stderr)}",
                                 "install Python's venv module (Debian/Ubuntu: apt install python3-venv), or make "
                                 f"a venv yourself, install {' '.join(repr(x) for x in REQUIREMENTS)} in it and set "
                                 f"{ENV_VAR} to its folder.", "venv")
        _pip_install(py, d, log)
        r = subprocess.run([str(py), "-c", _CHECK], capture_output=True, text=True, env=_child_env())
        if r.returncode != 0:
            raise InputError(d, f"mediapipe was installed but does not import:\n    {_tail(r.stdout + r.stderr)}",
                             _fix(d), "mediapipe")
        versions = r.stdout.split()
        (d / MARKER).write_text(json.dumps({"requirements": list(REQUIREMENTS), "python": str(py),
                                            "mediapipe": versions[0] if versions else None,
                                            "numpy": versions[1] if len(versions) > 1 else None}, indent=1))
        log(f"MediaPipe environment ready: {d}")
    return py


def run_worker(video: Path | str, frames: int, model_complexity: int = 1, progress: Callable[[int, int], None] | None = None,
               python: Path | None = None) -> dict:
    """Run mediapipe_worker.py on `video` (its first `frames` frames) in the MediaPipe environment;
    returns the arrays it wrote. progress(done, total) is called as frames finish."""
    import numpy as np

    py = Path(python) if python is not None else ensure()
    with tempfile.TemporaryDirectory(prefix="diffphy-mediapipe-") as td:
        out = Path(td) / "mediapipe.npz"
        cmd = [str(py), str(WORKER), str(video), str(out), "--frames", str(int(frames)),
               "--model-complexity", str(int(model_complexity))]
        # stderr to a file, not a pipe: MediaPipe's logging could fill a pipe and stall the worker
        with open(Path(td) / "stderr.txt", "w+") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=_child_env())
            errors, other, done = [], [], False
            try:
                for line in proc.stdout:
                    word, _, rest = line.strip().partition(" ")
                    if word == "progress" and progress is not None:
                        with contextlib.suppress(ValueError):
                            a, b = rest.split()
                            progress(int(a), int(b))
                    elif word == "done":
                        done = True
                    elif word == "error":
                        errors.append(rest)
                    elif line.strip():
                        other.append(line)
                rc = proc.wait()
            finally:
                if proc.poll() is None:  # interrupted (Ctrl-C): do not leave MediaPipe running
                    proc.kill()
                    proc.wait()
            err.seek(0)
            stderr = err.read()
        if rc != 0 or not done or not out.exists():
            what = "; ".join(errors) if errors else _tail("".join(other) + stderr)
            raise InputError(video, f"the MediaPipe worker failed (exit code {rc}): {what}",
                             f"if the environment is broken, delete {py.parent.parent} and run `{SETUP_COMMAND}`; "
                             f"the worker is {WORKER}, run by {py}.", "mediapipe")
        try:
            with np.load(out, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise InputError(out, f"the MediaPipe worker wrote an unreadable file ({e}).",
                             f"run `{SETUP_COMMAND}` to repair the environment, then estimate again.") from None
