"""Shared test setup: float64 JAX, a persistent compilation cache in a temp dir for the processes the
tests start (compiles dominate small tests), and session-wide fixtures so each MJX function is
compiled once per run.

The pytest process itself writes no cache entries: on a cold cache, a whole-suite run (fresh clone,
2-core CPU) aborted twice inside JAX's cache write (`put_executable_and_time`) at the same test,
which passed alone and in its own file with a cold cache; within one process the in-memory jit
caches and the shared window kernels already avoid recompiling."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("DIFFPHY_JAX_CACHE", str(Path(tempfile.gettempdir()) / "diffphy-test-jax-cache"))

import jax  # noqa: E402

from diffphy_core import jax_setup  # noqa: E402

jax_setup.PERSISTENT_CACHE = False  # also when a test calls the CLI in this process

from diffphy_core import kernel  # noqa: E402

#: every window layout the suite compiles stays compiled (7 in one run): with the studio's 4 the
#: files' layouts pushed each other out, and a later file compiled its layout again (a minute each
#: on the 2-core CPU; the NaN-rollout test's 100 s and the resume test's 95 s were such recompiles)
kernel.KERNEL_CACHE_SIZE = 32
jax.config.update("jax_enable_x64", True)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def shared_data_or_skip() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"needs the shared data folder {SHARED_DATA} (absent here)")
    return SHARED_DATA


#: tiny optimisation settings that still exercise windows, basins and stitching, with the default
#: preset's foot-slide term (test_pipeline holds the physics to skate no more than its input: with
#: the paper's loss alone a 3-step search left a toe dragging 27 mm at the demo's last frame) and
#: its low-pass of the PD targets
TINY = dict(window_steps=42, lookahead_s=2 / 30, basin_steps=2, iterations=3, sim_dt_s=0.005, w_slide=1000.0,
            target_lowpass=1)


def demo_motion(seconds: float = 3.0):
    """The demo motion seen by the demo camera: (shape, qpos (T, 71) world, world_from_camera,
    intrinsics, image size, fps), made by the project's generator."""
    from diffphy_core import synth

    spec = synth.motion.load_motion()
    shape = synth.motion.demo_body(spec)
    qpos = synth.motion.motion_qpos(spec, shape, seconds)
    Twc, K, size = synth.motion.demo_camera(spec)
    return shape, qpos, Twc, K, size, spec.fps


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory) -> Path:
    """A 1 s built-in demo clip (video, estimates, ground truth), made by the project's generator."""
    from diffphy_core import synth

    out = tmp_path_factory.mktemp("demo")
    synth.demo.make_demo(out, seed=0, seconds=1.0)
    return out


@pytest.fixture(scope="session")
def demo_estimates(demo_dir):
    from diffphy_core import estimates

    return estimates.load(demo_dir / "estimates.npz")


@pytest.fixture(scope="session")
def demo_setup(demo_estimates):
    from diffphy_core import pipeline

    return pipeline.prepare(demo_estimates.slice(0, 16))


@pytest.fixture(scope="session")
def tiny_settings():
    from diffphy_core.optimize import Settings

    return Settings(**TINY)


@pytest.fixture(scope="session")
def tiny_objective(demo_setup, tiny_settings):
    """The compiled window loss + gradient for the demo setup at TINY settings (compiled once)."""
    from diffphy_core import optimize

    plan = optimize.plan_windows(demo_setup.n_frames, demo_setup.fps, tiny_settings)
    return optimize.cached_objective(demo_setup, tiny_settings, plan)


#: test files whose tests compile a window rollout + gradient or drive the studio: the fast lane
#: (`pytest -m "not slow"`, README) leaves them to the full suite, which CI runs
_SLOW_FILES = {"test_pipeline.py", "test_continuity.py", "test_guard.py", "test_reliability_crash.py",
               "test_reliability_runs.py", "test_studio_app.py", "test_studio_resume.py", "test_studio_browser.py",
               "test_cli_reconstruct.py", "test_sim.py"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in _SLOW_FILES or item.get_closest_marker("browser") is not None:
            item.add_marker(pytest.mark.slow)
