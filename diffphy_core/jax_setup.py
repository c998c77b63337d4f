"""Process-wide JAX configuration: float64 (gradients feed BFGS) and a persistent compilation
cache, since compiling a rollout + gradient takes tens of seconds and is identical across runs."""
from __future__ import annotations

import os
from pathlib import Path


#: False: this process keeps no persistent cache (the test process sets it; tests/conftest.py says why)
PERSISTENT_CACHE = True


def cache_dir() -> Path:
    return Path(os.environ.get("DIFFPHY_JAX_CACHE", str(Path.home() / ".cache" / "diffphy" / "jax")))


def configure() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    if os.environ.get("DIFFPHY_NO_JAX_CACHE") or not PERSISTENT_CACHE:
        return
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: run without the disk cache
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
