"""``quick_jit``: few-call kernels compiled with :data:`QUICK_COMPILE` from the host, and
the plain ``jit`` inside a caller's trace (XLA takes compiler options only on an outermost
``jit``). References: ``jax.jit`` of the same function, SciPy's ``expm``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jbeam.compilation_cache import QUICK_COMPILE, quick_jit


def _expm_trace(a):
    return jnp.trace(jax.scipy.linalg.expm(a))


A = np.array([[-1.0, 2.0, 0.3], [0.0, -3.0, 1.0], [0.5, 0.0, -2.0]])


def test_quick_compile_options_are_accepted_by_this_xla():
    """Every option in QUICK_COMPILE is known to the installed XLA (an unknown one is an
    error at compile time)."""
    compiled = jax.jit(lambda x: x * 2.0).lower(1.0).compile(compiler_options=QUICK_COMPILE)
    assert float(compiled(1.5)) == 3.0
    assert QUICK_COMPILE["xla_backend_optimization_level"] == 0


def test_quick_jit_from_host_and_inside_traces():
    """The same numbers as jax.jit (and SciPy) from the host, under an outer jit, grad and
    vmap; the options-carrying jit itself cannot be nested, which is why the guard
    exists."""
    f = quick_jit(_expm_trace)
    ref = np.trace(scipy.linalg.expm(A))
    np.testing.assert_allclose(float(f(A)), ref, rtol=1e-13)
    assert f.quick._cache_size() == 1 and f.plain._cache_size() == 0   # the quick path
    np.testing.assert_allclose(float(jax.jit(lambda a: f(a) + 1.0)(A)), ref + 1.0, rtol=1e-13)
    g = jax.grad(f)(A)
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(_expm_trace)(A)),
                               rtol=1e-12)
    batch = jnp.stack([A, 2 * A])
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(batch)),
                               [ref, np.trace(scipy.linalg.expm(2 * A))], rtol=1e-12)
    with pytest.raises(ValueError, match="top-level"):
        jax.jit(lambda a: f.quick(a))(A)


def test_quick_jit_keeps_static_arguments():
    """jit keywords (static_argnames) pass through to both compiled forms."""
    f = quick_jit(lambda x, *, n: x ** n, static_argnames=("n",))
    assert float(f(2.0, n=3)) == 8.0
    assert float(jax.jit(lambda x: f(x, n=2))(3.0)) == 9.0


def test_the_installed_jaxlib_is_not_a_deadlocking_line(monkeypatch):
    """jaxlib 0.10.x and 0.11.0 split batched LAPACK kernels over the pool they run on and
    can deadlock (README, Troubleshooting); pyproject.toml excludes them and the installed
    one is not among them. The version rule against a table written here, and the
    warning an import gives on such a jaxlib (faked)."""
    import importlib.metadata as md

    import jbeam.compilation_cache as cc

    table = {"0.10.0": True, "0.10.2": True, "0.11.0": True, "0.11.1": False,
             "0.11.2": False, "0.9.2": False, "0.4.30": False, "0.12.0.1": False}
    assert {v: cc.deadlocking_jaxlib(v) for v in table} == table
    assert not cc.deadlocking_jaxlib(), md.version("jaxlib")
    monkeypatch.setattr(md, "version", lambda name: "0.10.2")
    with pytest.warns(RuntimeWarning, match="deadlock"):
        cc.warn_if_deadlocking_jaxlib()
