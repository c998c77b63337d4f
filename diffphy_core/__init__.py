"""DiffPhy core: physically plausible human motion from kinematic estimates.

Pure functions over arrays and a few dataclasses; no GUI code (see app/ for the studio).
World frame everywhere inside the core: z up, metres, seconds, radians, quaternions w-x-y-z.
"""
__version__ = "0.1.0"
