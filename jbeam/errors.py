"""The one place jbeam's exceptions live, plus the float64 precondition check.

Every error is a subclass of :class:`JBeamError` and of the builtin that fits it
(``ValueError`` for bad input, ``RuntimeError`` for numerical failure), so callers
can catch either.
"""

from __future__ import annotations

import jax
import numpy as np


class JBeamError(Exception):
    """Base class of every jbeam error."""


class ConfigError(JBeamError, ValueError):
    """A configuration value or file is invalid (names the key, value and range)."""


class ModelError(JBeamError, ValueError):
    """The structural or state-space model cannot be built as asked."""


class NearDegenerateModesError(JBeamError, RuntimeError):
    """Kept modes (or the first dropped one) are nearly repeated: eigen-gradients blow up."""


class SamplingError(JBeamError, ValueError):
    """A sampled pair is uncontrollable/unobservable, or N is below the controllability index."""


class PoleError(JBeamError, ValueError):
    """Requested poles are outside the unit circle, not self-conjugate, or repeated."""


class DesignInfeasibleError(JBeamError, RuntimeError):
    """The LMI for the POF gain is infeasible or was solved inaccurately."""


class NonFiniteError(JBeamError, RuntimeError):
    """A NaN or inf appeared in a result."""


def require_x64() -> None:
    """Raise if JAX would compute in float32.

    jbeam never flips global JAX configuration on import; entry points do.

    Raises:
        JBeamError: when ``jax_enable_x64`` is off.
    """
    if not jax.config.jax_enable_x64:
        raise JBeamError(
            "jbeam needs float64: call jax.config.update('jax_enable_x64', True) "
            "before creating any array (the jbeam CLI, tests and experiments do this)."
        )


def check_finite(name: str, value) -> None:
    """Raise :class:`NonFiniteError` naming ``name`` if ``value`` has a NaN or inf."""
    arr = np.asarray(value)
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise NonFiniteError(f"{name} has {bad} non-finite entries (NaN or inf)")


class DesignFailedError(JBeamError, RuntimeError):
    """The design step (G or K) failed for a configuration; the message says why."""
