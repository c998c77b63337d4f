"""Process-wide JAX configuration: XLA flags, float64 (gradients feed BFGS) and a persistent
compilation cache, since compiling a rollout + gradient takes tens of seconds and is identical
across runs."""
from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

#: XLA flags this package sets unless XLA_FLAGS already names them. XLA:CPU's fusion emitters (the
#: default codegen in jax 0.10) compiled the default window's loss + gradient in 62 s against 40 s
#: for the legacy emitters and ran it in 0.38 s against 0.33 s, gradients equal to 5e-15 (2-core
#: CPU, README "Speed"). GPU code is unaffected. Set only under the jaxlib series it was measured on:
#: XLA aborts the process on a flag it does not know (jaxlib 0.11.2 did on this one).
DEFAULT_XLA_FLAGS = {"--xla_cpu_use_fusion_emitters": "false"}
FLAGS_JAXLIB_SERIES = "0.10."


def _jaxlib_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ""


def apply_xla_flags(environ: MutableMapping[str, str] = os.environ) -> str:
    """Add DEFAULT_XLA_FLAGS to environ["XLA_FLAGS"], keeping any flag the user set; returns it.

    XLA reads the variable when JAX creates its first backend, so this runs when diffphy_core is
    imported (a process that computed with JAX before that keeps its own flags). Under another
    jaxlib series than FLAGS_JAXLIB_SERIES it changes nothing."""
    flags = environ.get("XLA_FLAGS", "").split()
    if not _jaxlib_version().startswith(FLAGS_JAXLIB_SERIES):
        return " ".join(flags)
    named = {f.split("=", 1)[0] for f in flags}
    flags += [f"{k}={v}" for k, v in DEFAULT_XLA_FLAGS.items() if k not in named]
    environ["XLA_FLAGS"] = " ".join(flags)
    return environ["XLA_FLAGS"]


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
