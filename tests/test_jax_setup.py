"""The XLA flags the package sets: a user's own XLA_FLAGS win, and the defaults reach JAX's backend."""
from __future__ import annotations

import subprocess
import sys

from diffphy_core import jax_setup


def test_defaults_are_added_and_a_users_flag_is_kept():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2"}
    out = jax_setup.apply_xla_flags(env)
    assert out.split() == ["--xla_cpu_use_fusion_emitters=true", "--xla_force_host_platform_device_count=2"]
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert "--xla_cpu_use_fusion_emitters=false" in jax_setup.apply_xla_flags(env).split()
    assert jax_setup.apply_xla_flags({}) == "--xla_cpu_use_fusion_emitters=false"


def test_another_jaxlib_series_gets_no_flags(monkeypatch):
    # XLA aborts on a flag it does not know (jaxlib 0.11 aborted on the CPU emitter flag)
    monkeypatch.setattr(jax_setup, "_jaxlib_version", lambda: "0.11.2")
    assert jax_setup.apply_xla_flags({"XLA_FLAGS": "--xla_dump_to=/tmp/x"}) == "--xla_dump_to=/tmp/x"
    assert jax_setup.apply_xla_flags({}) == ""


def test_flags_set_on_import_reach_the_backend():
    # a flag XLA only reads at backend creation: set through the same path, it must change the
    # device count JAX sees, which proves the variable is written before the backend exists
    code = ("import diffphy_core.jax_setup as s; s.DEFAULT_XLA_FLAGS['--xla_force_host_platform_device_count'] = '3';"
            "import importlib, diffphy_core; importlib.reload(diffphy_core); import jax; print(jax.device_count())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "3"
