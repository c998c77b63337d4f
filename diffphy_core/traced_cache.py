"""Traced programs kept on disk (`jax.export`), so that a warm process skips tracing.

JAX's persistent cache (jax_setup) keeps compiled programs, but its key is the traced program, so
every process first traces and lowers the window's loss + gradient again: 12.4 s of tracing and
1.8 s of lowering before the first evaluation of 4 s of Bandai walk on the 2-core CPU, against
4.6 s to fetch the compiled code (one run, `JAX_LOG_COMPILES=1`). This module serialises the traced
program the first time (`jax.export`) and deserialises it afterwards (milliseconds); its compiled
code then comes from the persistent cache as before.

The key (`program_key`) holds everything the program depends on: the caller's key (the kernel's
settings and shapes), the argument tree with its static data (the MJX model's structure), the
argument shapes and dtypes, the JAX backend, the versions of jax, jaxlib, mujoco and mujoco-mjx,
and the text of every module of this package. Any change there gives a new file; none can give a
stale program.

`enabled()`: DIFFPHY_TRACE_CACHE=on|off|auto (default auto: on a GPU only). The exported program is
the same arithmetic up to rounding (the default window's gradient 3e-13 from the directly traced
one's), and a run's basin hopping amplifies rounding into another draw; the CPU keeps the
arithmetic of the README's accuracy tables until they are rerun.
"""
from __future__ import annotations

import hashlib
import logging
import os
import pickle
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from . import jax_setup
from .atomic import write_atomic

if TYPE_CHECKING:
    import jax

log = logging.getLogger(__name__)
MODES = ("auto", "on", "off")


def enabled() -> bool:
    """Whether jitted kernels go through the disk cache in this process (module docstring)."""
    mode = os.environ.get("DIFFPHY_TRACE_CACHE", "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"DIFFPHY_TRACE_CACHE: {mode!r} is not one of {', '.join(MODES)}")
    if mode == "off" or os.environ.get("DIFFPHY_NO_JAX_CACHE") or not jax_setup.PERSISTENT_CACHE:
        return False
    if mode == "on":
        return True
    import jax

    return jax.default_backend() == "gpu"


def cache_dir() -> Path:
    return jax_setup.cache_dir() / "traced"


@lru_cache(maxsize=1)
def _code_digest() -> str:
    """Digest of this package's source and the versions that shape a traced program."""
    from importlib import metadata

    h = hashlib.sha256()
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            h.update(f"{name}={metadata.version(name)};".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name}=none;".encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def program_key(key: tuple, args: tuple) -> str:
    """File name of the program of `key` at `args` (module docstring: what it holds)."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(args)
    h = hashlib.sha256(_code_digest().encode())
    h.update(repr(key).encode())
    h.update(jax.default_backend().encode())
    h.update(pickle.dumps(treedef))
    for spec in map(_spec, leaves):
        h.update(f"{tuple(spec.shape)}{np.dtype(spec.dtype).str};".encode())
    return h.hexdigest()[:32]


def _spec(leaf) -> "jax.ShapeDtypeStruct":
    """Shape and dtype of an argument leaf (an array, or a Python / numpy scalar)."""
    import jax

    a = leaf if hasattr(leaf, "dtype") else np.asarray(leaf)
    return jax.ShapeDtypeStruct(np.shape(a), a.dtype)


class CachedJit:
    """`jax.jit(fn)` whose traced program is read from / written to the disk cache (when enabled()).
    Called with the same positional argument tree every time (a new tree makes a new program)."""

    def __init__(self, fn: Callable, key: tuple) -> None:
        import jax

        self.fn, self.key = fn, key
        self._plain = jax.jit(fn)
        self._calls: dict = {}  # argument treedef -> jitted exported call (False: export failed)
        self._enabled: bool | None = None  # enabled(), read at the first call
        self.source = "plain"  # how the last new program was had: plain, exported, loaded

    def lower(self, *args) -> "jax.stages.Lowered":
        """The directly traced program (jax.jit(fn).lower): what a cache entry was exported from."""
        return self._plain.lower(*args)

    def __call__(self, *args):
        import jax

        if self._enabled is None:
            self._enabled = enabled()
        if not self._enabled:
            return self._plain(*args)
        leaves, treedef = jax.tree_util.tree_flatten(args)
        call = self._calls.get(treedef)
        if call is None:
            call = self._calls[treedef] = self._program(args, leaves, treedef)
        if call is False:  # export failed once for this tree: the plain jit serves it
            return self._plain(*args)
        return call(*leaves)

    def _program(self, args, leaves, treedef):
        import jax
        from jax import export

        path = cache_dir() / f"{program_key(self.key, args)}.jaxexport"
        exported = None
        if path.exists():
            try:
                exported = export.deserialize(bytearray(path.read_bytes()))
                self.source = "loaded"
            except Exception as e:  # a truncated or foreign file: export afresh over it
                log.warning("traced-program cache: %s unreadable (%s); tracing again", path, e)
        if exported is None:
            def flat(*ls):
                return self.fn(*jax.tree_util.tree_unflatten(treedef, ls))

            try:
                exported = export.export(jax.jit(flat))(*map(_spec, leaves))
                blob = exported.serialize()
            except Exception as e:  # no flatbuffers, a custom call jax.export refuses, ...
                log.warning("traced-program cache: cannot export %s (%s); tracing each run", self.key[:1], e)
                return False
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(path, bytes(blob))
            except OSError as e:  # a read-only cache: this process still uses the exported program
                log.warning("traced-program cache: cannot write %s (%s)", path, e)
            self.source = "exported"
        return jax.jit(exported.call)
