"""DiffPhy core: physically plausible human motion from kinematic estimates.

Pure functions over arrays and a few dataclasses; no GUI code (see app/ for the studio).
World frame everywhere inside the core: z up, metres, seconds, radians, quaternions w-x-y-z.
"""
from .jax_setup import apply_xla_flags as _apply_xla_flags

__version__ = "0.1.0"
_apply_xla_flags()
