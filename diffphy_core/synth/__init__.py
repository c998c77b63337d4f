"""Synthetic data, one module each: `motion` (the procedural ground-truth motion, its virtual
camera and perfect estimates), `error_model` (`ErrorParams`, `corrupt`: estimator-like errors) and
`demo` (`make_demo`, `ensure_builtin_demo`: the `diffphy demo` clip and the built-in demo's cache).
Reach them as `synth.motion`, `synth.error_model`, `synth.demo`.
"""
from . import demo, error_model, motion

__all__ = ["demo", "error_model", "motion"]
