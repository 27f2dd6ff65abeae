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

__all__ = ["cache_dir", "cache_disabled", "enable_compilation_cache", "cache_is_warm"]

#: compilations faster than this [s] are not written (tiny ops cost more to store)
MIN_COMPILE_SECONDS = 0.0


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


def cache_is_warm(path: Path | None) -> bool:
    """True when ``path`` already holds compiled entries (a later run)."""
    try:
        return path is not None and any(Path(path).iterdir())
    except OSError:
        return False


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
