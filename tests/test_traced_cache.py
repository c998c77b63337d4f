"""traced_cache.CachedJit: a second process's kernel runs the serialised program without tracing
the Python function again, gives what numpy computes by hand, and a new key, new shapes or a broken
file never serve a stale program."""
import jax.numpy as jnp
import numpy as np
import pytest

from diffphy_core import jax_setup, traced_cache
from diffphy_core.traced_cache import CachedJit


@pytest.fixture
def cache_on(tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFPHY_TRACE_CACHE", "on")
    monkeypatch.setenv("DIFFPHY_JAX_CACHE", str(tmp_path))
    monkeypatch.delenv("DIFFPHY_NO_JAX_CACHE", raising=False)
    monkeypatch.setattr(jax_setup, "PERSISTENT_CACHE", True)
    return tmp_path / "traced"


class _Counted:
    """A function that counts how often JAX traces it (its Python body runs only while tracing)."""

    def __init__(self):
        self.traces = 0

    def __call__(self, x, d):
        self.traces += 1
        return {"y": jnp.sin(x) * d["a"]}, jnp.sum(x ** 2) + d["b"]


def _inputs(n=5):
    x = np.linspace(-1.0, 2.0, n)
    return x, {"a": np.full(n, 3.0), "b": np.float64(0.5)}


def _by_hand(x, d):
    return np.sin(x) * d["a"], np.sum(x ** 2) + d["b"]


def test_a_second_kernel_runs_the_stored_program_without_tracing(cache_on):
    fn = _Counted()
    x, d = _inputs()
    out = CachedJit(fn, ("t", 1))(x, d)
    assert fn.traces == 1 and len(list(cache_on.glob("*.jaxexport"))) == 1
    again = CachedJit(fn, ("t", 1))  # what a new process builds
    out2 = again(x, d)
    assert fn.traces == 1 and again.source == "loaded"
    y, s = _by_hand(x, d)
    for o in (out, out2):
        np.testing.assert_allclose(np.asarray(o[0]["y"]), y, rtol=1e-14)
        assert float(o[1]) == pytest.approx(s, rel=1e-14)


def test_a_new_key_or_new_shapes_make_a_new_program(cache_on):
    fn = _Counted()
    x, d = _inputs()
    CachedJit(fn, ("t", 1))(x, d)
    CachedJit(fn, ("t", 2))(x, d)
    x7, d7 = _inputs(7)
    out = CachedJit(fn, ("t", 1))(x7, d7)
    assert fn.traces == 3 and len(list(cache_on.glob("*.jaxexport"))) == 3
    np.testing.assert_allclose(np.asarray(out[0]["y"]), _by_hand(x7, d7)[0], rtol=1e-14)


def test_a_broken_file_is_traced_again_and_replaced(cache_on):
    fn = _Counted()
    x, d = _inputs()
    CachedJit(fn, ("t", 1))(x, d)
    (path,) = cache_on.glob("*.jaxexport")
    path.write_bytes(b"not a program")
    fresh = CachedJit(fn, ("t", 1))
    out = fresh(x, d)
    assert fresh.source == "exported" and fn.traces == 2
    np.testing.assert_allclose(np.asarray(out[0]["y"]), _by_hand(x, d)[0], rtol=1e-14)
    assert CachedJit(fn, ("t", 1)).__call__(x, d) is not None and fn.traces == 2  # the rewritten file loads


def test_off_writes_nothing_and_a_bad_mode_names_the_variable(cache_on, monkeypatch):
    monkeypatch.setenv("DIFFPHY_TRACE_CACHE", "off")
    fn = _Counted()
    x, d = _inputs()
    out = CachedJit(fn, ("t", 1))(x, d)
    np.testing.assert_allclose(np.asarray(out[0]["y"]), _by_hand(x, d)[0], rtol=1e-14)
    assert not cache_on.exists()
    monkeypatch.setenv("DIFFPHY_TRACE_CACHE", "sometimes")
    with pytest.raises(ValueError, match="DIFFPHY_TRACE_CACHE"):
        traced_cache.enabled()


def test_two_bodies_of_one_structure_share_one_program_key():
    """Bodies 1.6 m / 55 kg and 1.9 m / 90 kg: their MJX models differ in static (trace-time) data
    that MJX reads only for height fields; sim.put_model sets it to one value, so both clips reach
    the same traced program (one disk-cache file, not one per clip). The raw models' keys differ,
    which is what made every new clip trace and load its program again."""
    from mujoco import mjx

    from diffphy_core import body as body_mod
    from diffphy_core import sim
    from diffphy_core.scene import Scene

    models = [sim.build_model(body_mod.make_body(h, m), Scene()) for h, m in ((1.6, 55.0), (1.9, 90.0))]
    raw = [traced_cache.program_key(("k",), (mjx.put_model(m),)) for m in models]
    canonical = [traced_cache.program_key(("k",), (sim.put_model(m),)) for m in models]
    assert raw[0] != raw[1]
    assert canonical[0] == canonical[1]
    # the numbers that do differ are arguments, not static data
    a, b = (sim.put_model(m) for m in models)
    assert not np.allclose(np.asarray(a.body_mass), np.asarray(b.body_mass))
