"""Size limits you can read: memory and time estimates made before anything is allocated.

The CLI calls :func:`estimate` for a command and refuses (a one-line error with the
estimate) when the memory would exceed what the machine has available, or the time
would exceed :data:`MAX_SECONDS`; it prints the estimate on stderr when a run will take
more than :data:`ANNOUNCE_SECONDS`. The formulas are rough (within a factor of about 3)
and were fitted on a 2-core CI machine:

* FE model, ``n = 3 n_elements`` DOFs (dense ``eigh``): memory ``0.6 GB + 64 n^2`` bytes,
  time ``2e-9 n^3`` s (1024 elements: ~1 GB, ~1 min).
* Full-order spillover check (``jbeam design``): the same on ``2 n`` states, sampled
  ``N + 20`` times.
* POF LMI of size ``d = N m + p`` (cvxpy/Clarabel): ``12 s (d / 322)^2.8`` and
  ``0.8 GB (d / 322)^3`` (N = 160 with 2 actuators: 12 s, 1.5 GB).
* Sweep (banded FE and the O(n_el) subspace eigensolve of the lowest modes):
  ``2.5e-4 s max(1, n_elements / 16)`` per design after ~10 s of compilation, one batch
  of ``min(1024, n_designs)`` designs held at a time (~1600 n bytes each), ~400 bytes
  kept per design.
"""

from __future__ import annotations

import dataclasses
import math
import os

from jbeam.config import Config
from jbeam.errors import ConfigError

__all__ = ["Estimate", "estimate", "available_memory", "check_estimate", "MAX_SECONDS",
           "ANNOUNCE_SECONDS", "MAX_DESIGNS"]

#: Runs estimated longer than this are refused [s].
MAX_SECONDS = 6 * 3600.0
#: Runs estimated longer than this print their estimate on stderr first [s].
ANNOUNCE_SECONDS = 20.0
#: Largest ``jbeam sweep --n-designs``.
MAX_DESIGNS = 100_000_000

_GB = 1e9


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Memory [bytes] and time [s] of one command, and what drives them."""

    bytes: float
    seconds: float
    driver: str

    def describe(self) -> str:
        return f"~{_size(self.bytes)} and ~{_duration(self.seconds)} ({self.driver})"


def _size(b: float) -> str:
    return f"{b / _GB:.3g} GB" if b >= 0.1 * _GB else f"{b / 1e6:.3g} MB"


def _duration(s: float) -> str:
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.3g} h"


def _fe(n_dof: int) -> tuple[float, float]:
    return 0.6 * _GB + 64.0 * n_dof**2, 2e-9 * n_dof**3


def _lmi(config: Config, N: int) -> tuple[float, float]:
    d = N * max(config.patches.n_actuators, 1) + config.patches.n_sensors
    return 0.8 * _GB * (d / 322.0) ** 3, 12.0 * (d / 322.0) ** 2.8


def estimate(config: Config, command: str, *, n_designs: int | None = None,
             n_max: int | None = None, steps: int | None = None) -> Estimate:
    """Rough memory and time of ``jbeam <command>`` on ``config`` (see the module)."""
    n_el = config.beam.n_elements
    n = 3 * n_el
    mem, sec = _fe(n)
    driver = f"[beam].n_elements={n_el}"
    if command in ("design", "reproduce"):
        N = config.control.N
        m_full, s_full = _fe(2 * n)
        m_lmi, s_lmi = _lmi(config, N)
        fe_sec = sec + s_full * (N + 20) / 3.0 + 10.0
        mem, sec = max(mem, m_full) + m_lmi, fe_sec + s_lmi
        if s_lmi + 10.0 * m_lmi / _GB > fe_sec + 10.0 * m_full / _GB:
            driver = f"[control].N={N}"
    elif command == "sweep":
        k = int(n_designs or 1)
        batch = min(1024, k)
        per = 2.5e-4 * max(1.0, n_el / 16.0)          # banded FE, subspace eigensolve
        mem = 0.8 * _GB + batch * 1600.0 * n + 400.0 * k
        sec = 10.0 + per * k
        driver = f"{k} designs, [beam].n_elements={n_el}"
    elif command == "optimize":
        N_hi = n_max or config.control.N
        stages = max(1, N_hi - 2)
        m_lmi, s_lmi = _lmi(config, N_hi)
        mem = mem + m_lmi + 0.3 * _GB
        sec = stages * (15.0 + (steps or 30) * (0.02 + 60.0 * sec) + s_lmi) + 30.0
        driver = f"N up to {N_hi}, {steps or 30} steps per stage, [beam].n_elements={n_el}"
    return Estimate(float(mem), float(sec), driver)


def available_memory() -> float | None:
    """Memory the machine can still give [bytes] (``MemAvailable``), None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _knob(est: Estimate) -> str:
    """The setting that drives an estimate, without its value."""
    first = est.driver.split(",")[0]
    return first.split("=")[0] if "=" in first else "--n-designs" if "designs" in first \
        else first


def check_estimate(est: Estimate, *, memory: float | None = None) -> None:
    """Refuse an estimate the machine cannot do.

    Raises:
        ConfigError: the estimated memory exceeds 80 % of the available memory, or the
        estimated time exceeds :data:`MAX_SECONDS`.
    """
    memory = available_memory() if memory is None else memory
    if memory is not None and est.bytes > 0.8 * memory:
        raise ConfigError(
            f"too large for this machine: {est.describe()} needs more than the "
            f"{_size(memory)} of memory available; reduce {_knob(est)}")
    if not math.isfinite(est.seconds) or est.seconds > MAX_SECONDS:
        raise ConfigError(
            f"too long: {est.describe()} exceeds the {_duration(MAX_SECONDS)} limit; "
            f"reduce {_knob(est)}")
