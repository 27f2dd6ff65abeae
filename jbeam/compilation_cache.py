"""The persistent JAX compilation cache of the ``jbeam`` command.

XLA compiles every jitted function on its first call; on the paper's beam that is most of
a first ``jbeam design`` (about a minute on two CPU cores). With the cache on, compiled
code is written to a user cache folder and read back by later runs:

* the folder is ``$JBEAM_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jbeam/jax``, else
  ``~/.cache/jbeam/jax``;
* ``jbeam --no-cache ...`` or ``JBEAM_NO_CACHE=1`` turns it off (nothing is read or
  written); deleting the folder empties it.

The cache holds compiled code keyed by the function, its shapes and the JAX/XLA
versions and flags, so a stale entry is never used for another program; tracing still
runs every time. Library code never turns the cache on: only the CLI entry point does.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "cache_disabled", "enable_compilation_cache", "cache_is_warm",
           "mark_warm",
           "QUICK_COMPILE", "quick_jit", "deadlocking_jaxlib", "warn_if_deadlocking_jaxlib"]

#: compilations faster than this [s] are not written (tiny ops cost more to store)
MIN_COMPILE_SECONDS = 0.0


def deadlocking_jaxlib(jaxlib_version: str | None = None) -> bool:
    """True for a jaxlib whose CPU LAPACK kernels can deadlock: 0.10.x and 0.11.0 split a
    batched factorisation or triangular solve over the XLA intra-op thread pool that the
    kernel itself runs on, and block until the pieces finish; when every pool thread runs
    such a kernel at once (two at a time fill a 2-core machine's pool), none is left to
    run the pieces and the process waits forever at 0 % CPU (seen here in vmapped
    value_and_grad graphs: a test, the optimizer's gradient phase, a benchmark). 0.9.2 has
    no such split, and 0.11.1+ runs it inline in the open-source builds. ``None``: the
    installed jaxlib."""
    if jaxlib_version is None:
        from importlib.metadata import PackageNotFoundError, version
        try:
            jaxlib_version = version("jaxlib")
        except PackageNotFoundError:
            return False
    parts = jaxlib_version.split(".")
    return parts[:2] == ["0", "10"] or (parts[:2] == ["0", "11"] and parts[2:3] == ["0"])


def warn_if_deadlocking_jaxlib() -> None:
    """A RuntimeWarning when the installed jaxlib is one :func:`deadlocking_jaxlib` names."""
    if deadlocking_jaxlib():
        import warnings
        from importlib.metadata import version
        warnings.warn(f"jaxlib {version('jaxlib')} can deadlock on CPU in batched linear "
                      "algebra (a run then waits forever at 0 % CPU); jbeam needs jax and "
                      "jaxlib 0.9.2 (Python 3.11) or >= 0.11.1: pip install -e . picks one",
                      RuntimeWarning, stacklevel=2)


#: jaxlib lines whose XLA has the ``xla_cpu_use_fusion_emitters`` option (checked by
#: compiling with it; an unknown option is an error)
FUSION_EMITTER_LINES = ("0.9.", "0.10.")


def _quick_compile_options() -> dict:
    """XLA options for kernels that a command runs a few times (certification's gain
    solve, polish and loop checks, the fixed-point gain loss): their compilation is most
    of their cost. On the 2-core CI machine (jaxlib 0.10) one pipeline gradient compiles
    in 34 s at XLA's defaults, 17 s at backend optimisation level 0 and 7.6 s without the
    fusion emitters too, and runs in 13-20 ms either way. XLA's defaults are kept by
    the brute force's gain solver (1.5x slower with these options, on hundreds of
    layouts), the FE chain (its eigenvalues moved by 4e-12 relative, which the brute
    force's unconverged L-BFGS turned into 1 % of its best loss) and the exact-limit
    barrier (4x slower a Newton iteration). The gradient phase's vmapped envelope
    gradient has them (one call a step: 9.8 -> 4.9 s to compile). The fusion-emitter
    option is set only on the jaxlib lines known to have it
    (:data:`FUSION_EMITTER_LINES`)."""
    from importlib.metadata import PackageNotFoundError, version

    options = {"xla_backend_optimization_level": 0, "xla_cpu_multi_thread_eigen": False}
    try:
        if version("jaxlib").startswith(FUSION_EMITTER_LINES):
            options["xla_cpu_use_fusion_emitters"] = False
    except PackageNotFoundError:
        pass
    return options


#: ``jax.jit(..., compiler_options=QUICK_COMPILE)`` for few-call kernels (see above)
QUICK_COMPILE = _quick_compile_options()


def _in_trace() -> bool:
    """True inside a ``jit``/``grad``/``vmap`` trace (JAX's own test; where a JAX
    version lacks it, True: the plain ``jit``, which is safe everywhere)."""
    try:
        from jax._src.core import trace_state_clean
    except ImportError:                                 # pragma: no cover - other JAX
        return True
    return not trace_state_clean()


def quick_jit(fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)`` compiled with :data:`QUICK_COMPILE` when called
    from the host. XLA takes compiler options only on an outermost ``jit``; called inside
    a trace the plain ``jit`` is used: inside a caller's ``jit`` it is inlined into the
    caller's program (compiled with the caller's options), under a top-level ``grad`` or
    ``vmap`` it compiles on its own at XLA's defaults."""
    import functools

    import jax

    quick = jax.jit(fun, compiler_options=QUICK_COMPILE, **jit_kwargs)
    plain = jax.jit(fun, **jit_kwargs)

    @functools.wraps(fun)
    def call(*args, **kwargs):
        return (plain if _in_trace() else quick)(*args, **kwargs)

    call.quick, call.plain = quick, plain
    return call


def cache_disabled(flag: bool = False) -> bool:
    """True when ``--no-cache`` (``flag``) or ``JBEAM_NO_CACHE`` (not "", "0") says so."""
    env = os.environ.get("JBEAM_NO_CACHE", "").strip().lower()
    return bool(flag) or env not in ("", "0", "false", "no")


def cache_dir() -> Path:
    """The cache folder (see the module docstring); not created here."""
    if os.environ.get("JBEAM_CACHE_DIR"):
        return Path(os.environ["JBEAM_CACHE_DIR"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "jbeam" / "jax"


def _marker(path: Path, key: str) -> Path:
    """The file that says ``key`` (a command at one model size) finished once with this
    cache: in a ``jbeam-warm`` folder inside it (JAX reads only its ``*-cache`` files)."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in key)
    return Path(path) / "jbeam-warm" / safe


def cache_is_warm(path: Path | None, key: str | None = None) -> bool:
    """True when ``path`` already holds compiled entries (a later run); with ``key``
    (e.g. ``"design-el8-modes3-a2-s2-N10"``, :func:`mark_warm` after it finished) only
    when that command at that model size has run with this cache: compiled shapes
    depend on the mesh, the modes, the patches and N, so another size compiles again."""
    try:
        if path is None or not any(Path(path).iterdir()):
            return False
        return key is None or _marker(path, key).is_file()
    except OSError:
        return False


def mark_warm(path: Path | None, key: str) -> None:
    """Record that ``key`` finished with the cache at ``path`` (nothing where the cache
    is off or the marker cannot be written: the next run then says it compiles)."""
    if path is None:
        return
    try:
        m = _marker(path, key)
        m.parent.mkdir(parents=True, exist_ok=True)
        m.touch()
    except OSError:
        pass


def enable_compilation_cache(*, disabled: bool = False) -> Path | None:
    """Point JAX's persistent compilation cache at :func:`cache_dir`; returns the folder
    in use (one the caller already configured is kept), or None when the cache is off
    (``disabled``, ``JBEAM_NO_CACHE``) or the folder cannot be created. Call before the
    first compilation."""
    import jax

    if cache_disabled(disabled):
        return None
    if jax.config.jax_compilation_cache_dir:           # the caller chose one: keep it
        return Path(jax.config.jax_compilation_cache_dir)
    path = cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path
