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
* The gain step of ``jbeam design`` (``[control] gain = "optimal"``,
  :func:`design_gain_seconds`): ``GAIN_LBFGS`` s for the L-BFGS batch of every start,
  then ``GAIN_LIMIT_START f`` s per start for the exact-limit step (the barrier rounds
  and the exact whole-response checks), ``f = max(1, n_elements / 8)``; on a first run
  at a model size (the compilation cache cold or off) ``GAIN_COMPILE f`` s more. A
  simple model fitted on the 2-core machine at load ~3.5 (warm cache, the default 2
  starts: K = 0 and the LMI gain; from the progress lines' times): the paper's beam
  7.1 s (N = 10; 5.7 s at ``n_modes = 4``, 8.8 s at 5; N = 20, the barrier's L-BFGS
  branch past 64 entries, 8 s at load ~1.5 - N and n_modes barely move it), 16
  elements 17.3 s, a 0.30 m aluminium-faced 12-element beam 6.5 s (one start polished:
  the LMI start at the loss cap is not); first runs at a new size compiled 5 - 27 s
  more. Within a factor of about 2 there; not measured past 16 elements or N = 20.
* ``jbeam optimize`` (:func:`optimize_seconds`; fitted on a default run of the paper's
  beam - 890 s: brute force 85 s with its compilation, 30 steps of 4 starts 28 s after a
  69 s compilation, then local search and 7 certifications 708 s - and on a 16-start,
  6-step run on the same machine under 9x load, scaled by its brute force's speed; 4096
  starts took ~45 min in issue 19's report; certification refitted after it became
  2.3-2.8x faster: 7 certifications in ~45 s of a 205 s default run, and ~80 s for one
  two-start certification of the 0.30 m, 12-element beam; refitted again on 2026-12-24
  to a 58 s default run from a cold cache - compilation overlapping the brute force,
  420 layouts in ~11 s warm, 20 steps of 8 starts ~2 s, 1-2 s a certification - and a
  190 s run on 40 elements with 4 + 4 patches, 1 162 local-search designs in ~100 s of
  it): ``OPT_COMPILE`` s of compilation,
  ``OPT_LAYOUT`` s per brute-force layout (every layout of element-sized patches, up to
  5000; 420 on the paper's beam), ``OPT_STEP + OPT_START_STEP starts`` s per Adam step
  (``--steps``; the gains of all ``--starts`` re-optimized in vmapped blocks of 8), the
  local search's neighbours (its moves at N and N +- 1, and its jumps) at
  ``OPT_LAYOUT`` s each, and ``OPT_CERTIFY`` s per
  certification (``2 certify_top + 1`` of them: the top candidates, the brute force's
  best layouts and the winner again), each ``OPT_REFINE_STEP`` s longer per
  ``--refine-steps`` step on the LMI gain route; the per-design terms scale with
  ``n_elements / 8``.
* Sweep (banded FE and the O(n_el) subspace eigensolve of the lowest modes):
  ``2.5e-4 s max(1, n_elements / 16)`` per design after ~10 s of compilation, one batch
  of ``min(1024, n_designs)`` designs held at a time (~1600 n bytes each), ~400 bytes
  kept per design.
"""

from __future__ import annotations

import dataclasses
import math
import os

from jbeam.config import Config, layout_cells
from jbeam.errors import ConfigError

__all__ = ["Estimate", "estimate", "available_memory", "check_estimate", "MAX_SECONDS",
           "ANNOUNCE_SECONDS", "MAX_DESIGNS", "optimize_seconds", "brute_force_layouts",
           "design_gain_seconds"]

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
    knob: str = ""      # the setting to reduce, when the driver's first item is not it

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


#: ``jbeam design``'s gain step [s] (module docstring; a fitted model, within ~2x): the
#: L-BFGS batch, the exact-limit step per start, the compilation of a first run (per
#: ``n_elements / 8`` where more)
GAIN_LBFGS = 4.0
GAIN_LIMIT_START = 3.0
GAIN_COMPILE = 25.0
#: ``jbeam reproduce``'s compilation on a first run [s] (new-user run, 2 cores at load
#: 3.5: 36.2 s with an empty cache, 9.7 s warm; the estimate said ~10 s and printed none)
REPRODUCE_COMPILE = 25.0
#: the starts of ``jbeam design``'s gain solver (K = 0 and the LMI gain)
DESIGN_STARTS = 2

#: ``jbeam optimize``'s cost model [s] (module docstring; fitted, within a factor ~2)
OPT_COMPILE = 20.0
OPT_LAYOUT = 0.03
OPT_STEP = 0.05
OPT_START_STEP = 0.022
OPT_CERTIFY = 2.5
OPT_REFINE_STEP = 0.05
#: the optimizer's defaults the CLI does not expose (jbeam.search.optimize.OptimizeSettings)
OPT_CERTIFY_TOP = 3
#: local search: at most 4 rounds (a round that finds nothing ends it); a patch moves
#: up to 2 elements (A1,4/S3,6 -> A1,2/S3,6 in one move)
OPT_LOCAL_ROUNDS = 4
OPT_LOCAL_REACH = 2
#: then at most 2 rounds of jumps (a patch to any free element), and the moves again
#: where one helped
OPT_LOCAL_JUMPS = 2
OPT_EXHAUSTIVE_MAX = 5000
#: random layouts (or designs) screened for the starts where the brute force does not run
OPT_SCREEN = 64


def design_gain_seconds(config: Config, *, starts: int = DESIGN_STARTS,
                        compiled: bool = True) -> float:
    """The gain step of ``jbeam design`` [s] (the module's fitted model): 0 on the LMI
    gain route, else the L-BFGS batch plus the exact-limit step per start, and the
    compilation of a first run at this model size where ``compiled`` is False."""
    if config.control.gain != "optimal":
        return 0.0
    f = max(1.0, config.beam.n_elements / 8.0)
    return (GAIN_LBFGS + starts * GAIN_LIMIT_START * f
            + (0.0 if compiled else GAIN_COMPILE * f))


def brute_force_layouts(config: Config) -> int:
    """Layouts the optimizer's brute force visits: every placement of the actuators and
    sensors on distinct cells of the layout grid (:func:`~jbeam.config.layout_cells`:
    the elements when the patches are one element long), at most
    :data:`OPT_EXHAUSTIVE_MAX` (else 0: no brute force)."""
    n = layout_cells(config.beam, float(config.patches.length))
    m, p = config.patches.n_actuators, config.patches.n_sensors
    if not n or m + p > n:
        return 0
    k = math.comb(n, m) * math.comb(n - m, p)
    return k if k <= OPT_EXHAUSTIVE_MAX else 0


def optimize_seconds(config: Config, *, starts: int = 8, steps: int = 20,
                     exhaustive: bool = True, refine_steps: int = 0) -> dict[str, float]:
    """The time of each phase of ``jbeam optimize`` [s] (the module's cost model). With
    a ``[robust]`` family every gain solve and certification scales with its members
    (one gain on every member, every member checked)."""
    f = max(1.0, config.beam.n_elements / 8.0)
    f *= int(config.robust.members) if config.robust.enabled else 1
    layouts = brute_force_layouts(config) if exhaustive else 0
    m, p = config.patches.n_actuators, config.patches.n_sensors
    moves = 2 * OPT_LOCAL_REACH * (m + p) + m * p
    jumps = (m + p) * max(config.beam.n_elements - m - p, 0) + m * p
    certs = 2 * OPT_CERTIFY_TOP + 1 if layouts else OPT_CERTIFY_TOP + 1
    refine = refine_steps if config.control.gain == "lmi" else 0
    return {"compile": OPT_COMPILE,
            "brute force": OPT_LAYOUT * f * layouts,
            "screen": 0.0 if layouts else OPT_LAYOUT * f * (OPT_SCREEN + 1),
            "gradient steps": steps * f * (OPT_STEP + OPT_START_STEP * starts),
            # the best start: moves at N and N +- 1, then jumps at N
            "local search": OPT_LAYOUT * f * (3 * moves * OPT_LOCAL_ROUNDS
                                              + jumps * OPT_LOCAL_JUMPS),
            "certification": certs * f * (OPT_CERTIFY + OPT_REFINE_STEP * refine)}


def estimate(config: Config, command: str, *, n_designs: int | None = None,
             n_max: int | None = None, steps: int | None = None, starts: int | None = None,
             exhaustive: bool = True, refine_steps: int | None = None,
             compiled: bool = True) -> Estimate:
    """Rough memory and time of ``jbeam <command>`` on ``config`` (see the module).
    ``compiled``: False where the compilation cache is cold or off (``design``: the
    gain step's compilation is counted; ``reproduce``: :data:`REPRODUCE_COMPILE`)."""
    n_el = config.beam.n_elements
    n = 3 * n_el
    mem, sec = _fe(n)
    driver = f"[beam].n_elements={n_el}"
    if command in ("design", "reproduce"):
        N = config.control.N
        m_full, s_full = _fe(2 * n)
        m_lmi, s_lmi = _lmi(config, N)
        fe_sec = sec + s_full * (N + 20) / 3.0 + 10.0
        gain = (design_gain_seconds(config, compiled=compiled) if command == "design"
                else 0.0 if compiled else REPRODUCE_COMPILE)
        mem, sec = max(mem, m_full) + m_lmi, fe_sec + s_lmi + gain
        if s_lmi + 10.0 * m_lmi / _GB > fe_sec + 10.0 * m_full / _GB:
            driver = f"[control].N={N}"
        if gain > max(s_lmi, fe_sec) and command == "reproduce":
            driver = f"compiling on a first run ~{_duration(gain)} of it"
            return Estimate(float(mem), float(sec), driver)
        if gain > max(s_lmi, fe_sec):
            driver = (f"the gain solver ~{_duration(gain)} of it: {DESIGN_STARTS} starts"
                      + ("" if compiled else ", compiling on a first run")
                      + f", [beam].n_elements={n_el}")
            return Estimate(float(mem), float(sec), driver, "[beam].n_elements")
    elif command == "sweep":
        k = int(n_designs or 1)
        batch = min(1024, k)
        per = 2.5e-4 * max(1.0, n_el / 16.0)          # banded FE, subspace eigensolve
        mem = 0.8 * _GB + batch * 1600.0 * n + 400.0 * k
        sec = 10.0 + per * k
        driver = f"{k} designs, [beam].n_elements={n_el}"
    elif command == "optimize":
        N_hi = n_max or config.control.N
        m_lmi, s_lmi = _lmi(config, N_hi)
        mem = mem + m_lmi + 0.3 * _GB
        starts, steps = int(starts or 8), int(steps or 20)
        refine = int(config.control.refine_steps if refine_steps is None else refine_steps)
        phases = optimize_seconds(config, starts=starts, steps=steps, exhaustive=exhaustive,
                                  refine_steps=refine)
        layouts = brute_force_layouts(config) if exhaustive else 0
        certs = 2 * OPT_CERTIFY_TOP + 1 if layouts else OPT_CERTIFY_TOP + 1
        sec = sum(phases.values()) + s_lmi * certs
        top = max(phases, key=phases.get)
        knob = {"brute force": "--no-exhaustive", "gradient steps": "--starts",
                "screen": "--screen",
                "certification": ("[control] refine_steps" if refine
                                  else "[beam].n_elements"),
                "local search": "[beam].n_elements", "compile": "[beam].n_elements"}[top]
        what = f"{certs} certifications" if top == "certification" else top
        driver = (f"{what} ~{_duration(phases[top])} of it; --starts {starts} x --steps "
                  f"{steps}, " + (f"{layouts} brute-force layouts, " if layouts else "")
                  + f"N up to {N_hi}, [beam].n_elements={n_el}"
                  + (f", [robust].members={config.robust.members}"
                     if config.robust.enabled else ""))
        return Estimate(float(mem), float(sec), driver, knob)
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
    if est.knob:
        return est.knob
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
