"""Cap the threads of the OpenBLAS libraries that NumPy and SciPy load, at run time.

Why: on a loaded 2-core machine (load 7-9) a demo clip that took 9-19 s with one BLAS thread took
84-113 s with OpenBLAS's default of one thread per core (README, "Many clips"): its threads
spin-wait for cores that other processes hold. Ray's workers get OMP_NUM_THREADS=1 from Ray;
this gives a clip run in the driver process the same. The environment variables only work before
the library loads, which the CLI passes long before it knows the command, hence the library call.
"""
from __future__ import annotations

import ctypes
import os
from typing import Mapping

#: the setter's name in a system OpenBLAS, its 64-bit-integer build, and the scipy-openblas wheels'
SETTERS = ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
           "scipy_openblas_set_num_threads64_")
#: set by the user (or by Ray): OpenBLAS already took its thread count from them, which we keep
ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "GOTO_NUM_THREADS")


def loaded_openblas() -> list[str]:
    """Paths of the OpenBLAS libraries mapped into this process (Linux; elsewhere none)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "/" in line}
    except OSError:
        return []
    return sorted(p for p in paths if "openblas" in os.path.basename(p).lower())


def limit(n: int = 1, environ: Mapping[str, str] = os.environ) -> list[str]:
    """Set n threads in every loaded OpenBLAS unless the environment chose a count; returns the
    libraries changed. Libraries loaded later keep their default."""
    if any(environ.get(k) for k in ENV):
        return []
    done = []
    for path in loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in SETTERS:
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.argtypes, fn.restype = [ctypes.c_int], None
                fn(int(n))
                done.append(path)
                break
    return done
