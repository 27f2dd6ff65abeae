"""The outer optimizer: the deployed gain's cost, a brute force to beat, a certified answer.

One run (:func:`optimize`); every value below is the design cost of the gain that would
be deployed - K optimized directly on the cost by :mod:`jbeam.design.gains` - never that of a
surrogate gain:

1. **Brute force** (a layout grid - the elements of element-sized patches, or
   patch-long cells whose edges lie on the FE mesh: :attr:`DesignProblem.cells` - at
   most ``settings.exhaustive_max`` layouts, 420 on the paper's beam): every layout at
   the base tau and N, each with its gain optimized from K = 0 (the open loop is
   stable), in vmapped blocks. Its best layouts are the starts; elsewhere the starts
   are the base design and the best of a screen (element-sized patches: the
   :func:`structured_layouts` - a group packed at the clamp - and random layouts).
2. **Gradient phase.** Adam on tau, and on the centres unless the brute force saw
   every layout (:func:`trains_centres`; element-sized patches then move through their
   relaxed coverage). At each step the gradient is that of the loss at the *held* gain
   of each start (``design_loss(..., K=K)``): at a gain stationary for the cost, the
   envelope theorem makes it the gradient of the optimized cost; then the gain is
   re-optimized, warm-started, at the new design. The loss a step reports is that of
   the deployed gain, up to the voltage penalty (continued from
   ``settings.voltage_continuation`` of its weight to all of it) that certification
   turns into a constraint. Every ``settings.n_every`` steps each start tries N - 1 and
   N + 1 (gains re-optimized) and moves where the loss is lower.
3. **Discrete answers.** Every start is rounded (element-sized patches to distinct
   elements, :func:`snap_layout`; longer ones with their edges onto the mesh,
   :func:`snap_to_mesh`); the best start (``settings.local_starts`` of them) gets up
   to ``settings.local_rounds`` rounds of local search at its tau (element-sized: a
   patch to any free element within ``settings.local_reach`` elements; on a fine mesh:
   a patch shifted by up to that many elements; an actuator and a sensor exchanged,
   N +- 1), each neighbour's gain optimized; where no neighbour is better, up to
   ``settings.local_jumps`` rounds of jumps (a patch to anywhere on the beam) and the
   moves again where one helped. Every candidate is ranked by its loss as built - its
   patches on the mesh - not the relaxed design's; the local search's runner-ups (the
   best at another N first) are candidates too.
4. **Certification.** The ``settings.certify_top`` best distinct candidates go through
   :func:`jbeam.design.certify.certify` with their gain as the solver's start (polished to the
   exact voltage limit over every arrival phase, the full-order check); the winner is
   certified again from K = 0 and from the LMI gain too, and the best is kept. Each
   candidate records the stages that produced it (``OptimizeResult.provenance``). The
   certification and the gradient phase are compiled in a background thread while the
   first stage computes (:func:`_warm_up`).

**The paper's route** (``[control] gain = "lmi"``, :attr:`DesignProblem.lmi_route`):
every stage scores a design by the least-norm surrogate of its injection gain G at the
poles instead of a solved gain, the gradient phase trains the poles too (through the
parametric G), and each candidate is certified with the POF LMI solved in cvxpy at its
fixed point (no re-solve of the winner: the LMI gain is that route's answer).

Long runs are safe: a checkpoint (``checkpoint.json`` + ``checkpoint.npz``: plain data,
never a pickle) is written atomically every ``settings.checkpoint_every`` steps and on
SIGINT; ``resume=True`` continues to the result an uninterrupted run reaches, and refuses
a checkpoint whose hash (configuration, weights, settings) differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.optimize import linear_sum_assignment

from jbeam.config import Config, shortest_decimals
from jbeam.control.pof_design import delta_controllability_index
from jbeam.design.certify import CertifiedDesign
from jbeam.design.gains import PENALTY_STAGES
from jbeam.design.objective import (
    DesignParams,
    DesignSpace,
    LossWeights,
)
from jbeam.design.problem import DesignProblem, stack, take
from jbeam.design.references import discrete_layouts, optax_promotion
from jbeam.errors import ConfigError, JBeamError
from jbeam.limits import OPT_LOCAL_JUMPS, OPT_LOCAL_REACH, OPT_LOCAL_ROUNDS, OPT_SCREEN
from jbeam.model.statespace import build_state_space
from jbeam.progress import Heartbeat, ProgressLine, is_terminal

__all__ = ["OptimizeSettings", "OptimizeResult", "optimize", "snap_layout", "local_search",
           "brute_force", "solved_evaluator", "envelope_evaluator", "run_hash",
           "structured_layouts", "InterruptedRun", "BRUTE_BEST_STAGE"]


@dataclasses.dataclass(frozen=True)
class OptimizeSettings:
    """Settings of :func:`optimize` (all part of the checkpoint hash).

    Attributes:
        starts: designs optimized in parallel: the best layouts of the brute force where
            it runs (a layout grid, at most ``exhaustive_max`` layouts), else the base
            design and the best of the screen. 8 (one vmapped block) and 20 steps rather
            than 4 x 30: on 40 elements with 4 + 4 patches, seed 1, the search loss
            went 0.64 -> 0.5621 for ~800 gain solves (the gradient levels off by ~step
            15; more starts cover more of a 5.4e9-layout space).
        steps: Adam steps (on tau, and on the centres where :func:`trains_centres`),
            each with the gradient at the held deployed gain and the gain re-optimized.
        learning_rate: Adam step size on the unconstrained parameters, at the first step.
        learning_rate_final: the step size decays on a cosine to this fraction of
            ``learning_rate`` at the last step (a constant step left the centres on
            40 elements oscillating about element boundaries: 0.5607 after 30 steps
            against 0.5571 decayed, one seed).
        block: designs per vmapped call.
        n_max: largest N (default the base's N); N runs over nu..n_max.
        tau_bounds: (tau_min, tau_max) [s] (default (tau/4, 2 tau) of the base).
        relaxed_smoothing: where the gradient moves the centres, their patch edges are
            smoothed by a Gaussian of this many element lengths (0: the exact, piecewise
            linear coverage, whose kinks at element boundaries the gradient cannot
            cross smoothly); rounding, local search and certification are exact. Not on
            by default: on 40 elements with 4 + 4 patches (seed 10) 0.5 lowered the
            relaxed loss (0.5574) but the rounded and locally searched answer was worse
            (0.5785) than the exact coverage's.
        n_every: steps between the N +- 1 moves.
        checkpoint_every: steps between checkpoints.
        certify_top: distinct candidates certified at the end (0: none, the gradient
            phase only).
        recertify_winner: certify the best certified candidate again from K = 0 and
            from the LMI gain (the gain solver's other starts) and keep the better; False
            certifies each candidate from its own gain only (a placement study's budget).
        local_rounds: at most this many rounds of discrete local search around the best
            start at its tau and N, every neighbour's gain optimized (0 = none); a round
            that finds nothing better ends it.
        local_reach: a local-search move takes a patch to any free element at most this
            many elements away (1: the adjacent ones only).
        local_jumps: after the local search's moves converge, at most this many rounds
            of jumps - a patch to any free place on the beam, at the search's N - and
            where one lowers the loss the moves again (0: none). On 40 elements with
            4 + 4 patches one round (272 designs) took the rounded layout from 0.5590
            to 0.5534 (the moves of 2 elements had stopped there).
        local_starts: the best this many starts get a local search (0: the best one; the
            gradient phase has refined every start - on 40 elements with 4 + 4 patches a
            local search around each of 4 starts took ~1 750 of a run's ~2 100 gain
            solves).
        exhaustive_max: the brute force runs where there are at most this many layouts
            (420 on the paper's beam).
        seed: seed of the random starts and the screen (used only where there is no
            brute force: on the paper's beam the starts are the brute force's best
            layouts and the run does not depend on the seed).
        screen: where the brute force does not run, this many random designs (distinct
            random layouts for element-sized patches, else random centres, tau and N)
            have their gains optimized at once, and the best ``starts - 1`` join the
            base design as the starts (0: ``starts - 1`` random starts, unscreened).
        voltage_continuation: the voltage-penalty weight starts at this fraction of its
            final value and grows geometrically to it over the steps (exact-penalty
            continuation: performance first, then the limit; the certified loss and
            every candidate ranking use the final weight).
    """

    starts: int = 8
    steps: int = 20
    learning_rate: float = 0.1
    learning_rate_final: float = 0.05
    relaxed_smoothing: float = 0.0
    block: int = 8
    n_max: int | None = None
    tau_bounds: tuple[float, float] | None = None
    n_every: int = 10
    checkpoint_every: int = 10
    certify_top: int = 3
    recertify_winner: bool = True
    local_rounds: int = OPT_LOCAL_ROUNDS
    local_reach: int = OPT_LOCAL_REACH
    local_jumps: int = OPT_LOCAL_JUMPS
    local_starts: int = 0
    exhaustive_max: int = 5000
    seed: int = 0
    voltage_continuation: float = 1e-3
    screen: int = OPT_SCREEN

    def __post_init__(self):
        for name in ("starts", "steps", "block", "n_every", "checkpoint_every",
                     "local_reach"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}={v!r}: must be an integer >= 1")
        for name in ("local_rounds", "local_jumps", "seed", "certify_top",
                     "exhaustive_max", "screen", "local_starts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}={v!r}: must be an integer >= 0")
        if not (isinstance(self.voltage_continuation, (int, float))
                and 0 < self.voltage_continuation <= 1):
            raise ValueError(f"voltage_continuation={self.voltage_continuation!r}: must lie "
                             "in (0, 1]")
        if not (isinstance(self.learning_rate, (int, float)) and self.learning_rate > 0):
            raise ValueError(f"learning_rate={self.learning_rate!r}: must be > 0")
        if not (isinstance(self.relaxed_smoothing, (int, float))
                and 0 <= self.relaxed_smoothing <= 10):
            raise ValueError(f"relaxed_smoothing={self.relaxed_smoothing!r}: must lie in "
                             "[0, 10] element lengths")
        if not (isinstance(self.learning_rate_final, (int, float))
                and 0 < self.learning_rate_final <= 1):
            raise ValueError(f"learning_rate_final={self.learning_rate_final!r}: must lie "
                             "in (0, 1] (a fraction of learning_rate)")


class InterruptedRun(JBeamError):
    """SIGINT or SIGTERM during :func:`optimize`: the checkpoint of the last finished
    step is written; resume to continue.

    Attributes:
        signum: the signal (2 = SIGINT, 15 = SIGTERM); the CLI exits with 128 + signum.
    """

    def __init__(self, message: str, signum: int | None = None):
        super().__init__(message)
        if signum is None:          # raised while handling the KeyboardInterrupt
            signum = getattr(sys.exc_info()[1], "signum", None) or _SIGNALS["signum"]
        self.signum = int(signum or signal.SIGINT)


#: the signal state of the gradient loop (see :class:`_DeferredSignals`)
_SIGNALS: dict = {"signum": None, "forced": False}


class _DeferredSignals:
    """SIGINT and SIGTERM wait for the end of the gradient step under way.

    While one is alive (the gradient loop of :func:`optimize`, main thread only), the
    first signal only sets :attr:`pending` (the loop checks it at the step boundary,
    writes the checkpoint and stops: never a half-updated state); a second one stops
    at once, and then :func:`_save_checkpoint` keeps the last consistent checkpoint
    rather than write a half-finished step. :meth:`restore` puts the previous handlers
    back.
    """

    def __init__(self, progress: bool = True):
        import threading

        _SIGNALS.update(signum=None, forced=False)
        self.progress = progress
        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handle)

    @property
    def pending(self) -> bool:
        return _SIGNALS["signum"] is not None

    def _handle(self, signum, frame):
        if _SIGNALS["signum"] is None:
            _SIGNALS["signum"] = signum
            if self.progress:
                print(("\n" if is_terminal(sys.stderr) else "")      # end a drawn bar
                      + "stopping after this step to write a consistent checkpoint (again "
                      "to stop now, keeping the previous checkpoint)", file=sys.stderr,
                      flush=True)
            return
        _SIGNALS["forced"] = True
        exc = KeyboardInterrupt(f"signal {signum}")
        exc.signum = _SIGNALS["signum"]
        raise exc

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous = {}


@dataclasses.dataclass(frozen=True)
class OptimizeResult:
    """What :func:`optimize` returns.

    Attributes:
        best: the best certified design (None if none certified).
        candidates: every certified candidate, best first.
        history: (starts, steps) loss of each start at each step.
        N_history: (starts, steps) N of each start.
        winner: index of the start the best candidate came from.
        space, weights, settings: what the run used; nu: controllability index.
        evaluations: designs evaluated (loss or loss + gradient).
        provenance: for each candidate, the stages that produced it (which start, the
            gradient on tau and N, local search).
        brute_force: the brute force's summary (every layout at the base tau and N, each
            gain optimized) or why there was none.
        stopped: why the gradient phase stopped early (None if it did not).
        seconds: wall time [s].
        search_losses: for each candidate, the loss the search ranked it by before
            certification (:func:`solved_evaluator`'s: the solver's gain, the voltage limit
            a penalty on the gradient path's arrival phases, that penalty included).
    """

    best: CertifiedDesign | None
    candidates: list
    history: np.ndarray
    N_history: np.ndarray
    winner: int | None
    space: DesignSpace
    weights: LossWeights
    settings: OptimizeSettings
    nu: int
    evaluations: int
    stopped: str | None
    seconds: float
    evaluate: object = dataclasses.field(default=None, repr=False, compare=False)
    provenance: list = dataclasses.field(default_factory=list)
    brute_force: dict | None = None
    search_losses: list = dataclasses.field(default_factory=list)
    problem: DesignProblem | None = dataclasses.field(default=None, repr=False,
                                                      compare=False)


def _brute_summary(brute: dict | None, base: Config) -> dict | None:
    """JSON-ready summary of the brute force (best layout and cost, top 10)."""
    if brute is None or brute.get("kind") != "exhaustive":
        return brute
    top = [{"actuators": list(map(int, a)), "sensors": list(map(int, s_)), "loss": float(v)}
           for (a, s_), v in zip(brute["layouts"][:10], brute["losses"][:10], strict=True)]
    return {"kind": "exhaustive", "layouts": len(brute["layouts"]),
            "tau_s": float(base.control.tau), "N": int(base.control.N),
            "gain": "optimized from K = 0 (jbeam.design.gains, before the exact-limit polish)",
            "starts": "the optimizer starts from the best layouts of this brute force: "
                      "the seed does not enter the run",
            "best": top[0], "top": top, "seconds": float(brute["seconds"])}


# --- evaluation: every value through the DesignProblem ---------------------------------

def solved_evaluator(problem: DesignProblem, block: int, executor=None):
    """``f(params_batch, N_batch, K0=None, pr=problem, stages=PENALTY_STAGES) ->
    (loss (B,), K (B, n_max m, p))``: each design's cost at its gain optimized by
    :mod:`jbeam.design.gains` from ``K0`` (zeros: the open loop), in blocks of ``block``
    (:meth:`DesignProblem.solve`). The value is the one the deployed gain gives before
    the exact-limit polish. ``executor`` (any ``concurrent.futures.Executor``, e.g. a
    dask ``Client(...).get_executor()``): the batch in chunks of ``8 block`` on it."""
    def run(params, N, K0=None, pr=problem, stages=PENALTY_STAGES):
        if executor is None:
            return pr.solve(params, N, K0, stages=stages, block=block)
        return _solve_on(executor, pr, params, N, K0, stages=stages, block=block)

    return run


def _solve_part(problem, params, N, K0, stages, block):
    """One chunk of :meth:`DesignProblem.solve` (a worker's job; host arrays back)."""
    jax.config.update("jax_enable_x64", True)
    start = () if K0 is None else (K0,)
    loss, K = problem.solve(params, np.asarray(N), *start, stages=stages, block=block)
    return np.asarray(loss), np.asarray(K)


def _submit_chunks(executor, problem, params, N, K0, *, stages, block: int, chunk: int):
    """Futures of :func:`_solve_part` over consecutive chunks of ``chunk`` designs."""
    n = int(np.shape(N)[0])
    return [executor.submit(_solve_part, problem, take(params, slice(i, i + chunk)),
                            np.asarray(N)[i:i + chunk],
                            None if K0 is None else np.asarray(K0)[i:i + chunk],
                            stages, block) for i in range(0, n, chunk)]


def _solve_on(executor, problem, params, N, K0=None, *, stages, block: int):
    """:meth:`DesignProblem.solve` of a batch, its chunks on ``executor``, in order."""
    parts = [f.result() for f in _submit_chunks(executor, problem, params, N, K0,
                                                 stages=stages, block=block,
                                                 chunk=8 * block)]
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def envelope_evaluator(problem: DesignProblem, block: int):
    """``f(params_batch, N_batch, K_batch, pr=problem) -> (loss (B,), grad)``: the loss at
    the held gains and its gradient in the design variables
    (:meth:`DesignProblem.value_and_grad`, the envelope theorem)."""
    def run(params, N, K, pr=problem):
        return pr.value_and_grad(params, N, K, block=block)

    return run


# --- discrete layouts ----------------------------------------------------------------

def snap_layout(centres, n_elements: int, length: float) -> list[int]:
    """Nearest discrete layout: distinct 1-based elements by an optimal assignment
    (minimum total squared distance between centres and element mid-points)."""
    centres = np.asarray(centres, dtype=float)
    mids = (np.arange(n_elements) + 0.5) * length / n_elements
    rows, cols = linear_sum_assignment((centres[:, None] - mids[None, :]) ** 2)
    out = np.empty(centres.size, dtype=int)
    out[rows] = cols + 1
    return out.tolist()


def snap_to_mesh(centres, patch_length: float, n_elements: int, length: float):
    """Centres [m] whose patch edges lie on element boundaries of the FE mesh: each left
    edge rounded to the nearest boundary, then moved just enough (in the patches' order
    along the beam) that none overlaps the previous one and all lie on the beam. None
    where the patch is not a whole number of elements long, or they cannot fit."""
    l = float(length) / int(n_elements)
    k = float(patch_length) / l
    if not abs(k - round(k)) <= 1e-9 * max(k, 1.0) or round(k) < 1:
        return None
    k = int(round(k))
    c = np.asarray(centres, dtype=float)
    order = np.argsort(c, kind="stable")
    left = np.rint((c - float(patch_length) / 2) / l).astype(int)
    end = 0
    for i in order:                                  # no overlap, left to right
        left[i] = max(left[i], end)
        end = left[i] + k
    end = int(n_elements)
    for i in order[::-1]:                            # on the beam, right to left
        left[i] = min(left[i], end - k)
        end = left[i]
    if left.min() < 0:
        return None
    return shortest_decimals((left + k / 2) * l, l)              # 0.071875, not ...01


def _neighbours(act, sen, n_el, reach: int = 1):
    """Layouts one move away: a patch to a free element at most ``reach`` elements
    away, or an actuator and a sensor exchanged."""
    out = []
    both = list(act) + list(sen)
    for k in range(len(both)):
        for step in [d for r in range(1, reach + 1) for d in (-r, r)]:
            e = both[k] + step
            if 1 <= e <= n_el and e not in both:
                new = list(both)
                new[k] = e
                out.append((sorted(new[:len(act)]), sorted(new[len(act):])))
    for i in range(len(act)):
        for j in range(len(sen)):
            a, s = list(act), list(sen)
            a[i], s[j] = sen[j], act[i]
            out.append((sorted(a), sorted(s)))
    return out


def _frozen(state):
    """A hashable copy of a search state (lists of elements, or a tuple of edges)."""
    return tuple(tuple(x) if isinstance(x, list) else x for x in state)


def _hill_climb(evaluate, params_of, moves_of, state, N: int, nu: int, n_max: int,
                rounds: int, seen: dict | None = None):
    """Discrete best-improvement hill climbing: each round evaluates every neighbour of
    ``state`` (``moves_of(state)``) at N and at N +- 1 (within nu..n_max), and N +- 1
    alone, in one batched call of ``evaluate(params_batch, N_batch) -> (loss, ...)``
    (``params_of(state)`` the design of a state); it moves to the best where that is
    lower and stops where none is. ``seen``: a dict that records every design's loss
    (``{(frozen state, N): loss}``). Returns (state, N, loss, evaluations)."""
    seen = {} if seen is None else seen
    cur = float(evaluate(stack([params_of(state)]), np.asarray([N]))[0][0])
    seen[(_frozen(state), N)] = cur
    evals = 1
    for _ in range(rounds):
        moves = moves_of(state)
        near = [n for n in (N - 1, N + 1) if nu <= n <= n_max]
        cands = ([(m, N) for m in moves] + [(state, n) for n in near]
                 + [(m, n) for m in moves for n in near])
        losses = evaluate(stack([params_of(m) for m, _ in cands]),
                          np.asarray([n for _, n in cands]))[0]
        evals += len(cands)
        losses = np.where(np.isfinite(losses), losses, np.inf)
        seen.update({(_frozen(st), n): float(v) for (st, n), v in zip(cands, losses)})
        k = int(np.argmin(losses))
        if not losses[k] < cur * (1 - 1e-12):
            break
        (state, N), cur = cands[k], float(losses[k])
    return state, N, cur, evals


def _climb_and_jump(evaluate, params_of, near, far, state, N: int, nu: int, n_max: int,
                    rounds: int, jumps: int, seen: dict | None = None):
    """:func:`_hill_climb` over the ``near`` moves (and N +- 1); then, for ``jumps``
    rounds at most, over the ``far`` moves at that N (a patch to any free place on the
    beam: a step of a few elements cannot carry a patch across the ones it would have to
    pass, or down a slope that rises first); where a jump lowered the loss, the near
    moves again (``seen``: :func:`_hill_climb`'s record). Returns (state, N, loss,
    evaluations)."""
    state, N, cur, evals = _hill_climb(evaluate, params_of, near, state, N, nu, n_max,
                                       rounds, seen)
    if jumps:
        far_state, _, far_loss, ev = _hill_climb(evaluate, params_of, far, state, N, N, N,
                                                 jumps, seen)
        evals += ev
        if far_loss < cur:
            state, N, cur, ev = _hill_climb(evaluate, params_of, near, far_state, N, nu,
                                            n_max, rounds, seen)
            evals += ev
    return state, N, cur, evals


def local_search(evaluate, problem: DesignProblem, params, act, sen, N: int, nu: int,
                 n_max: int, rounds: int, reach: int = 1, jumps: int = 0,
                 seen: dict | None = None) -> tuple[list, list, int, float, int]:
    """Discrete hill climbing from ``(act, sen, N)`` with the continuous variables of
    ``params`` fixed (:func:`_climb_and_jump` over :func:`_neighbours`: a patch to a free
    element within ``reach``, an actuator and a sensor exchanged, N +- 1; then ``jumps``
    rounds of a patch to any free element; ``seen`` records every design's loss).
    Returns (act, sen, N, loss, evaluations)."""
    n_el = problem.base.beam.n_elements
    (act, sen), N, cur, evals = _climb_and_jump(
        evaluate, lambda st: problem.at_layout(params, st[0], st[1]),
        lambda st: _neighbours(st[0], st[1], n_el, reach),
        lambda st: _neighbours(st[0], st[1], n_el, n_el), (act, sen), N, nu, n_max,
        rounds, jumps, seen)
    return act, sen, N, cur, evals


def _shifts(left, m: int, k: int, n_el: int, reach: int):
    """Mesh layouts one move away from the patches' left edges ``left`` (elements from
    the clamp, actuators first, each patch ``k`` elements long): one patch shifted by up
    to ``reach`` elements onto free elements of the beam, or an actuator and a sensor
    exchanged."""
    left = tuple(int(x) for x in left)
    out = []
    for i in range(len(left)):
        for d in [s for r in range(1, reach + 1) for s in (-r, r)]:
            e = left[i] + d
            if 0 <= e <= n_el - k and all(abs(e - left[j]) >= k
                                          for j in range(len(left)) if j != i):
                out.append(left[:i] + (e,) + left[i + 1:])
    for i in range(m):
        for j in range(m, len(left)):
            sw = list(left)
            sw[i], sw[j] = left[j], left[i]
            out.append(tuple(sw))
    return out


def mesh_local_search(evaluate, problem: DesignProblem, params, centres, N: int, nu: int,
                      n_max: int, rounds: int, reach: int = 1, jumps: int = 0,
                      seen: dict | None = None):
    """The local search of patches a whole number of elements long on a fine mesh: from
    ``centres`` [m] (edges on the mesh, :func:`snap_to_mesh`), :func:`_climb_and_jump`
    over shifts of one patch by up to ``reach`` elements and actuator-sensor exchanges
    (then ``jumps`` rounds of shifts to anywhere on the beam), every design's edges on
    the mesh (certifiable as it is; ``seen`` records every design's loss, keyed by the
    left edges). Returns (centres, N, loss, evaluations)."""
    base = problem.base
    n_el, L = base.beam.n_elements, float(base.beam.length)
    l, lp = L / n_el, float(base.patches.length)
    k = int(round(lp / l))
    m = base.patches.n_actuators
    to_centres = lambda left: shortest_decimals((np.asarray(left) + k / 2) * l, l)
    left0 = tuple(int(v) for v in np.rint((np.asarray(centres) - lp / 2) / l))

    def params_of(left):
        c = to_centres(left)
        return problem.at_centres(params, c[:m], c[m:])

    left, N, cur, evals = _climb_and_jump(
        evaluate, params_of, lambda st: _shifts(st, m, k, n_el, reach),
        lambda st: _shifts(st, m, k, n_el, n_el), left0, N, nu, n_max, rounds, jumps,
        seen)
    return to_centres(left), N, cur, evals


#: the brute force's finished chunks in the output folder (continued by a rerun)
BRUTE_FORCE_FILE = "brute_force.npz"
#: each candidate as it is certified (JSON lines; a stopped run keeps what it certified)
CERTIFIED_FILE = "certified.jsonl"
#: the provenance of the brute force's best layout at the base tau and N as a candidate
#: (certified from K = 0, as the brute force solved it; ``certify_brute_force`` reuses it)
BRUTE_BEST_STAGE = "brute force #1 (at the base tau and N)"


def _read_partial(path: Path | None, key: str, N: int, n_layouts: int):
    """The finished chunks ``(done, losses, K)`` of an earlier brute force of the same run
    (``key``, ``N`` and layout count) saved at ``path``; ``(0, [], [])`` if there is none
    or it belongs to another run or cannot be read (it is then recomputed)."""
    if path is None or not Path(path).is_file():
        return 0, [], []
    try:
        with np.load(path, allow_pickle=False) as z:
            if (str(z["key"]) != key or int(z["N"]) != int(N)
                    or int(z["n_layouts"]) != n_layouts):
                return 0, [], []
            done, bl, bK = int(z["done"]), np.asarray(z["losses"]), np.asarray(z["K"])
    except Exception:                   # unreadable: a cache, recomputed, never trusted
        return 0, [], []
    if not (0 < done <= n_layouts and bl.shape[0] == done and bK.shape[0] == done):
        return 0, [], []
    return done, [bl], [bK]


def _write_partial(path: Path, key: str, N: int, n_layouts: int, losses, Ks) -> None:
    """Save the finished chunks atomically (a temporary file, then a rename)."""
    bl, bK = np.concatenate(losses), np.concatenate(Ks)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, key=np.asarray(key), N=np.asarray(int(N)), n_layouts=np.asarray(n_layouts),
                 done=np.asarray(bl.shape[0]), losses=bl, K=bK)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def brute_force(problem: DesignProblem, N: int, *, block: int = 8, progress: bool = False,
                stages=PENALTY_STAGES, partial: Path | None = None, key: str = "",
                executor=None) -> dict:
    """Every discrete layout at the base tau and ``N``, each with its gain optimized from
    K = 0 (the open loop is stable) - the bar the optimizer must clear. Returns a dict:
    ``layouts`` and ``losses`` sorted best first, their gains ``K``, ``seconds``.

    With ``partial`` (a file path) the finished chunks are saved there after every chunk,
    under ``key`` (the run's hash), and a file of the same run is continued from, so an
    interrupted brute force (an hour on a 12-element beam) loses at most one chunk.
    ``executor`` (e.g. a dask ``Client(...).get_executor()``): the chunks solved there,
    all submitted at once and taken back in order (the same results, saved as before)."""
    t0 = time.perf_counter()
    layouts = problem.layouts()
    p0 = problem.params()
    if progress:
        per = problem.base.beam.n_elements // problem.cells
        grid = ("" if problem.element_sized else
                f" of {problem.cells} patch-long cells ({per} elements each)")
        how = ("each scored by the surrogate gain of G at the base poles (the LMI "
               "route)" if problem.lmi_route else "each gain optimized from K = 0")
        print(f"brute force: {len(layouts)} layouts{grid} at tau = "
              f"{1e3 * float(problem.base.control.tau):g} ms, N = {N}, {how}, {block} per "
              "call (the first call compiles)", file=sys.stderr, flush=True)
    start, losses, Ks = _read_partial(partial, key, N, len(layouts))
    if progress and start:
        print(f"brute force: {start}/{len(layouts)} layouts already done in {partial}, "
              "continuing", file=sys.stderr, flush=True)
    batch = stack([problem.at_layout(p0, a, s) for a, s in layouts])
    step = max(block, 8 * block)
    line = ProgressLine()
    done = start
    rest = take(batch, slice(start, None))
    futures = (None if executor is None else iter(_submit_chunks(
        executor, problem, rest, np.full(len(layouts) - start, N), None, stages=stages,
        block=block, chunk=step)))
    try:
        for i in range(start, len(layouts), step):      # progress every few blocks
            part = take(batch, slice(i, i + step))
            n = min(step, len(layouts) - i)
            with Heartbeat(f"brute force: layouts {i + 1}-{i + n}"
                           + (" (the first call compiles)" if i == start else ""),
                           enabled=progress):
                bl, bK = (problem.solve(part, np.full(n, N), stages=stages, block=block)
                          if futures is None else next(futures).result())
            losses.append(np.asarray(bl))
            Ks.append(np.asarray(bK))
            if partial is not None:
                _write_partial(Path(partial), key, N, len(layouts), losses, Ks)
            done = i + n
            if progress:
                el = time.perf_counter() - t0
                line.update(f"brute force: {done}/{len(layouts)} layouts ({el:.0f} s, ~"
                            f"{el / max(done - start, 1) * (len(layouts) - done):.0f} s "
                            "left)", final=done == len(layouts))
    except KeyboardInterrupt:
        line.close()
        kept = (f"the {done} finished layouts are in {partial}; rerun the same command "
                "(with or without --resume) to continue from them" if partial is not None
                and done else "no chunk had finished (nothing kept)" if partial is not None
                else "no --out: nothing saved")
        raise InterruptedRun(f"interrupted in the brute force at {done}/{len(layouts)} "
                             f"layouts; {kept}") from None
    line.close()
    bl = np.concatenate(losses)
    bK = np.concatenate(Ks)
    bl = np.where(np.isfinite(bl), bl, np.inf)
    order = np.argsort(bl, kind="stable")
    return {"layouts": [layouts[k] for k in order], "losses": bl[order], "K": bK[order],
            "seconds": time.perf_counter() - t0, "kind": "exhaustive", "N": int(N)}


# --- checkpoints -----------------------------------------------------------------------

def _fingerprint(tree) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return json.dumps([str(treedef)] + [np.asarray(x, dtype=float).round(15).tolist()
                                        for x in leaves])


def run_hash(base: Config, weights: LossWeights, space: DesignSpace,
             settings: OptimizeSettings) -> str:
    """sha256 of everything that defines a run (a resume must match it)."""
    text = "|".join([_fingerprint(base), _fingerprint(weights), _fingerprint(space),
                     json.dumps(dataclasses.asdict(settings), sort_keys=True, default=str)])
    return hashlib.sha256(text.encode()).hexdigest()


def _save_checkpoint(out: Path, meta: dict, arrays: dict) -> None:
    """Write ``checkpoint.npz`` (the arrays, and ``meta`` as ``_meta``) and
    ``checkpoint.json`` (``meta``), each atomically (a temporary file, fsync, rename).

    Skipped after a forced stop (a second Ctrl-C in mid-step, :class:`_DeferredSignals`):
    the previous checkpoint, of a finished step, stays."""
    if _SIGNALS["forced"]:
        return
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(meta, allow_nan=False)
    tmpj = out / "checkpoint.json.tmp"
    with tmpj.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    tmp = out / "checkpoint.npz.tmp"
    with tmp.open("wb") as fh:
        np.savez(fh, _meta=np.asarray(text), **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out / "checkpoint.npz")
    os.replace(tmpj, out / "checkpoint.json")


#: the arrays of a checkpoint besides the parameter leaves p0.., bp0.. and Adam's o0..
_CHECKPOINT_ARRAYS = {"N": "i", "best_N": "i", "history": "f", "N_hist": "i",
                      "best_loss": "f", "frozen": "b"}


class _Bad(Exception):
    """What is wrong with a checkpoint (turned into one ConfigError line)."""


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _read_checkpoint(out: Path) -> tuple[dict, dict]:
    """(meta, arrays) of the checkpoint in ``out``, checked for everything that does not
    need the run: both files, their formats, the keys, types, shapes, finiteness and
    the step. Raises :class:`_Bad` naming the file."""
    jpath, npath = out / "checkpoint.json", out / "checkpoint.npz"
    missing = [p.name for p in (jpath, npath) if not p.is_file()]
    if len(missing) == 2:
        raise _Bad(f"no checkpoint in {out} (expected checkpoint.json and checkpoint.npz)")
    if missing:
        raise _Bad(f"{out / missing[0]} is missing: the checkpoint in {out} is incomplete")
    try:
        return _read_checkpoint_files(jpath, npath)
    except _Bad as exc:
        raise _Bad(f"corrupt checkpoint: {exc}") from None


def _read_checkpoint_files(jpath: Path, npath: Path) -> tuple[dict, dict]:
    try:
        meta = json.loads(jpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise _Bad(f"{jpath} is not readable JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise _Bad(f"{jpath} must hold a JSON object, not {type(meta).__name__}")
    for key, ok, what in (("hash", lambda v: isinstance(v, str), "a string"),
                          ("step", lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
                          ("evaluations", lambda v: _is_int(v) and v >= 0,
                           "an integer >= 0"),
                          ("stopped", lambda v: v is None or isinstance(v, str),
                           "null or a string")):
        if key not in meta:
            raise _Bad(f"{jpath} has no key {key!r}")
        if not ok(meta[key]):
            raise _Bad(f"{jpath}: {key!r} = {meta[key]!r} must be {what}")
    try:
        with np.load(npath, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 - zipfile, zlib, numpy: all "unreadable"
        raise _Bad(f"{npath} is not a readable .npz archive ({type(exc).__name__}: "
                   f"{' '.join(str(exc).split())})") from None
    embedded = arrays.pop("_meta", None)
    if embedded is not None and str(embedded) != json.dumps(meta, allow_nan=False):
        raise _Bad(f"{jpath} does not match {npath.name} (edited by hand, or the two were "
                   "written by different steps)")
    for name, kind in _CHECKPOINT_ARRAYS.items():
        if name not in arrays:
            raise _Bad(f"{npath} has no array {name!r}")
        if arrays[name].dtype.kind != kind and not (kind == "i" and
                                                    arrays[name].dtype.kind == "u"):
            raise _Bad(f"{npath}: array {name!r} has dtype {arrays[name].dtype}, expected "
                       f"{ {'i': 'integers', 'f': 'floats', 'b': 'booleans'}[kind] }")
    hist = arrays["history"]
    if hist.ndim != 2:
        raise _Bad(f"{npath}: 'history' has shape {hist.shape}, expected (starts, steps)")
    S, T = hist.shape
    for name in ("N", "best_N", "best_loss", "frozen"):
        if arrays[name].shape != (S,):
            raise _Bad(f"{npath}: {name!r} has shape {arrays[name].shape}, expected ({S},) "
                       "(one per start)")
    if arrays["N_hist"].shape != (S, T):
        raise _Bad(f"{npath}: 'N_hist' has shape {arrays['N_hist'].shape}, expected "
                   f"({S}, {T})")
    if meta["step"] > T:
        raise _Bad(f"{jpath}: 'step' = {meta['step']} exceeds the {T} steps of the run")
    for prefix in ("p", "bp", "o"):
        names = sorted((k for k in arrays if k.startswith(prefix) and k[len(prefix):]
                        .isdigit()), key=lambda k: int(k[len(prefix):]))
        if [int(k[len(prefix):]) for k in names] != list(range(len(names))) or not names:
            raise _Bad(f"{npath}: the arrays {prefix}0, {prefix}1, ... are missing or not "
                       "numbered in sequence")
        for k in names:
            a = arrays[k]
            if a.dtype.kind not in "fiub":
                raise _Bad(f"{npath}: array {k!r} has dtype {a.dtype}, expected numbers")
            if not np.all(np.isfinite(a)):
                raise _Bad(f"{npath}: array {k!r} has non-finite entries (NaN or inf)")
            if prefix != "o" and (a.ndim < 1 or a.shape[0] != S):
                raise _Bad(f"{npath}: array {k!r} has shape {a.shape}, expected {S} starts "
                           "first")
    return meta, arrays


def check_checkpoint_files(out: str | Path) -> None:
    """Check the checkpoint in ``out`` as far as that is possible without the run (CLI
    ``--resume``, before any work).

    Raises:
        ConfigError: one line naming the file and what is wrong with it.
    """
    try:
        _read_checkpoint(Path(out))
    except _Bad as exc:
        if str(exc).startswith("no checkpoint") and (Path(out) / BRUTE_FORCE_FILE).exists():
            return          # stopped in the brute force: it continues from its own file
        what = "start without --resume" if str(exc).startswith("no checkpoint") else \
            "delete it (or pass --overwrite) to start afresh"
        raise ConfigError(f"--resume: {exc}; {what}") from None


def _load_checkpoint(out: Path, expected_hash: str, *, like: dict | None = None,
                     starts: int | None = None, steps: int | None = None):
    """(meta, arrays) of the checkpoint in ``out``, checked (:func:`_read_checkpoint`),
    of this run (``expected_hash``) and, when given, of its shapes: ``like`` maps the
    prefixes "p", "bp", "o" to the pytrees whose leaves the arrays restore, ``starts``
    and ``steps`` are the run's.

    Raises:
        ConfigError: one line naming the file and what is wrong.
    """
    out = Path(out)
    try:
        meta, arrays = _read_checkpoint(out)
        npath = out / "checkpoint.npz"
        if meta["hash"] != expected_hash:
            raise _Bad(f"the checkpoint in {out} was written for a different "
                       "configuration, weights or settings; start without --resume or use "
                       "another --out")
        S, T = arrays["history"].shape
        if starts is not None and S != starts:
            raise _Bad(f"{npath} holds {S} starts; this run has {starts}")
        if steps is not None and T != steps:
            raise _Bad(f"{npath} holds {T} steps; this run has {steps}")
        for prefix, tree in (like or {}).items():
            leaves = jax.tree_util.tree_leaves(tree)
            names = [k for k in arrays if k.startswith(prefix) and k[len(prefix):].isdigit()]
            if len(names) != len(leaves):
                raise _Bad(f"{npath} has {len(names)} arrays {prefix}0.., expected "
                           f"{len(leaves)}")
            for i, leaf in enumerate(leaves):
                a = arrays[f"{prefix}{i}"]
                if a.shape != np.shape(leaf):
                    raise _Bad(f"{npath}: array '{prefix}{i}' has shape {a.shape}, "
                               f"expected {np.shape(leaf)}")
    except _Bad as exc:
        raise ConfigError(f"--resume: {exc}") from None
    return meta, arrays


# --- the run -----------------------------------------------------------------------------

#: the random starts (where there is no brute force): raw centres ~ N(0, 1.5) (their
#: sigmoid covers the beam with a mild preference for its middle), raw log tau ~ N(0, 1)
#: (about the middle half of [tau_min, tau_max] in log tau); poles are not trained
RANDOM_START_SPREAD = {"centre": 1.5, "log_tau": 1.0}


def _random_starts(problem: DesignProblem, n: int, nu: int, seed: int):
    """The base design and ``n - 1`` random ones (seeded), with random N in nu..n_max."""
    rng = np.random.default_rng(seed)
    base, space = problem.base, problem.space
    m, p = base.patches.n_actuators, base.patches.n_sensors
    p0 = problem.params()
    starts, Ns = [p0], [int(base.control.N)]
    for _ in range(n - 1):
        starts.append(dataclasses.replace(
            p0, actuator=jnp.asarray(rng.normal(0, RANDOM_START_SPREAD["centre"], m)),
            sensor=jnp.asarray(rng.normal(0, RANDOM_START_SPREAD["centre"], p)),
            log_tau=jnp.asarray(rng.normal(0, RANDOM_START_SPREAD["log_tau"]))))
        Ns.append(int(rng.integers(nu, space.n_max + 1)))
    return stack(starts), np.asarray(Ns)


def random_layouts(n_elements: int, n_actuators: int, n_sensors: int, n: int,
                   seed: int) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """``n`` distinct random layouts (1-based elements, no element shared), seeded;
    every layout, in :func:`~jbeam.design.problem.discrete_layouts` order, where there
    are at most ``n``."""
    m, p = n_actuators, n_sensors
    total = math.comb(n_elements, m) * math.comb(n_elements - m, p)
    if total <= n:
        return [(tuple(a), tuple(s)) for a, s in discrete_layouts(n_elements, m, p)]
    rng = np.random.default_rng(seed)
    seen, out = set(), []
    while len(out) < n:                 # total > n: a new layout turns up quickly
        cells = rng.permutation(n_elements)[:m + p] + 1
        lay = (tuple(sorted(cells[:m].tolist())), tuple(sorted(cells[m:].tolist())))
        if lay not in seen:
            seen.add(lay)
            out.append(lay)
    return out


def structured_layouts(n_elements: int, n_actuators: int, n_sensors: int
                       ) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """The screen's structured layouts (1-based elements, none shared): one group of
    patches packed at the clamp - where a cantilever's low modes strain the core most, so
    an actuator (or a sensor) there has the most authority - and the other packed beside
    it, spread evenly over the rest of the beam, or packed at the tip; actuators first,
    then the same with sensors at the clamp. Distinct, in that order; none where the
    patches do not fit."""
    n, out = n_elements, []
    for sensors_first, (first, second) in enumerate(((n_actuators, n_sensors),
                                                    (n_sensors, n_actuators))):
        if first + second > n:
            return []
        packed = tuple(range(1, first + 1))
        rest = n - first
        spread = tuple(sorted({first + 1 + int((k + 0.5) * rest / second)
                               for k in range(second)}))
        for other in (tuple(range(first + 1, first + second + 1)), spread,
                      tuple(range(n - second + 1, n + 1))):
            lay = (other, packed) if sensors_first else (packed, other)
            if len(set(other)) == second and lay not in out:
                out.append(lay)
    return out


def _screened_starts(problem: DesignProblem, solve, S: int, nu: int, n_max: int,
                     settings: OptimizeSettings):
    """The starts where the brute force does not run: the base design and the best
    ``S - 1`` of ``settings.screen`` designs - for element-sized patches the
    :func:`structured_layouts` and random layouts, else random designs - each gain
    optimized from K = 0 in one batched call (:attr:`OptimizeSettings.screen`). Returns
    (params, N, K, origin, gain solves, screen summary or None)."""
    base = problem.base
    R = settings.screen
    if R == 0 or S == 1:
        params, N = _random_starts(problem, S, nu, settings.seed)
        N = np.clip(N, nu, n_max)
        _, K = solve(params, N)
        origin = ["the base design"] + [f"random start {k}" for k in range(1, S)]
        return params, N, jnp.asarray(K), origin, S, None
    p0 = problem.params()
    N0 = int(np.clip(int(base.control.N), nu, n_max))      # the base N, within the search
    if problem.element_sized:
        pa = base.patches
        m = pa.n_actuators
        cells = snap_layout(np.asarray(pa.centres), base.beam.n_elements,
                            float(base.beam.length))
        base_lay = (tuple(sorted(cells[:m])), tuple(sorted(cells[m:])))
        # the structured layouts first (patches packed at the clamp, ...), then random
        # ones: R in all
        fixed = [lay for lay in structured_layouts(base.beam.n_elements, m, pa.n_sensors)
                 if lay != base_lay][:R]
        lays = fixed + [lay for lay in random_layouts(base.beam.n_elements, m,
                                                      pa.n_sensors, R + len(fixed) + 1,
                                                      settings.seed)
                        if lay != base_lay and lay not in fixed][:R - len(fixed)]
        cand = stack([p0] + [problem.at_layout(p0, a, s_) for a, s_ in lays])
        Ns = np.full(len(lays) + 1, N0)
        names = [f"screened {'structured' if k < len(fixed) else 'random'} layout "
                 f"A{list(a)}/S{list(s_)}" for k, (a, s_) in enumerate(lays)]
    else:
        cand, Ns = _random_starts(problem, R + 1, nu, settings.seed)
        Ns = np.clip(Ns, nu, n_max)
        names = [f"screened random design {k}" for k in range(1, R + 1)]
    losses, Ks = solve(cand, Ns)
    losses = np.where(np.isfinite(losses), losses, np.inf)
    pick = 1 + np.argsort(losses[1:], kind="stable")[:S - 1]
    keep = np.concatenate([[0], pick])
    params = take(cand, jnp.asarray(keep))
    origin = ["the base design"] + [
        f"{names[k - 1]} (#{r + 1} of {len(names)} in the screen)" for r, k in enumerate(pick)]
    summary = {"designs": int(len(names)), "kind": "layouts" if problem.element_sized
               else "random designs", "best_loss": float(np.min(losses[1:])),
               "base_loss": float(losses[0]), "seconds": None}
    return (params, np.asarray(Ns)[keep], jnp.asarray(Ks[keep]), origin, len(names) + 1,
            summary)


def _scored_words(problem: DesignProblem) -> str:
    """How a design is scored, in words: its gain optimized (the deployed gain) or the
    surrogate gain of G (the LMI route)."""
    return ("scored by the surrogate gain of G (the LMI route)" if problem.lmi_route
            else "with its gain optimized")


def _starts_words(n: int, screen: int = 0, element_sized: bool = True,
                  scored: str = "with its gain optimized") -> str:
    """The starts :func:`_screened_starts` gives for ``n`` starts, in words."""
    k = n - 1
    if not k:
        return "the base design only"
    if screen:
        what = ("structured and random layouts" if element_sized else "random designs")
        return (f"the base design + the best {k} of {screen} {what} (screened, each one "
                f"{scored})")
    return f"the base design + {k} random start{'s' if k > 1 else ''}"


def _bar_line(history, step: int, steps: int, weight: float, seconds: float,
              width: int = 30) -> str:
    """The gradient phase's progress line after ``step`` of ``steps`` (1-based) from
    ``history`` ((starts, steps) losses, NaN for a frozen start): the lowest loss over
    the starts at this step and the lowest of any step so far (with its step); ``weight``
    the voltage-penalty weight of this step as a fraction of its final value (the loss
    carries that penalty, so it can rise as the weight grows)."""
    seen = np.asarray(history, dtype=float)[:, :step]
    per_step = np.array([np.nanmin(c) if np.any(np.isfinite(c)) else np.inf
                         for c in seen.T])
    now = float(per_step[-1])
    k_low = int(np.argmin(per_step))
    lowest = float(per_step[k_low])
    fill = int(width * step / steps)
    return (f"[{'#' * fill}{'.' * (width - fill)}] step {step}/{steps}: loss {now:.5g} "
            f"(lowest start, this step), lowest so far {lowest:.5g} (step {k_low + 1}); "
            f"voltage-penalty weight x{weight:.2g} of final ({seconds:.0f} s)")


def _say(progress: bool, text: str) -> None:
    if progress:
        print(text, file=sys.stderr, flush=True)


def trains_centres(problem: DesignProblem, brute) -> bool:
    """Whether the gradient phase moves the patch centres: unless the brute force has
    seen every layout of the layout grid. There the layout is searched exhaustively and
    then locally (element by element, :func:`local_search`, or on a fine mesh by shifts
    of whole elements, :func:`mesh_local_search`), and the gradient trains tau: a
    patch whose edges lie on element boundaries sits at a kink of its coverage, where
    the gradient cannot descend (on 64 elements the cell optimum lowered the loss by
    0.07 % along its gradient over 0.1 mm and rose beyond). Elsewhere - element-sized
    patches on a beam too large to enumerate (through their relaxed coverage, then
    rounded to distinct elements, :func:`snap_layout`), or patches of any length with
    no layout grid - the centres move."""
    return not (brute is not None and brute.get("kind") == "exhaustive")


def _trained_words(centres: bool, poles: bool = False) -> str:
    """What the gradient phase moves, in words: tau and N (N by +-1 trials), the patch
    centres where they are trained (:func:`trains_centres`) and the injection poles on
    the LMI route."""
    return ("centres, " if centres else "") + ("poles, " if poles else "") + "tau, N"


def _design_words(cfg: Config) -> str:
    """A candidate's layout, tau and N in words (centres in mm)."""
    mm = lambda c: ", ".join(f"{1e3 * float(x):.4g}" for x in np.atleast_1d(c))
    return (f"actuators at {mm(cfg.patches.actuator_centres)} mm, sensors at "
            f"{mm(cfg.patches.sensor_centres)} mm, tau {1e3 * float(cfg.control.tau):.4g}"
            f" ms, N {int(cfg.control.N)}")


def _record_certified(out, run_key: str, k: int, stage: str, cd) -> None:
    """Append one certified (or not) candidate to ``out/certified.jsonl`` the moment it
    is done: its layout, tau, N, gain and certificate (a run stopped later keeps it;
    ``run`` is the run's hash, so rows of earlier runs in the same folder are told
    apart)."""
    if out is None:
        return
    cfg = cd.config
    row = {"run": run_key, "candidate": k, "stage": stage, "certified": bool(cd.certified),
           "reasons": list(cd.reasons),
           "actuator_centres_m": np.atleast_1d(cfg.patches.actuator_centres).tolist(),
           "sensor_centres_m": np.atleast_1d(cfg.patches.sensor_centres).tolist(),
           "patch_length_m": float(cfg.patches.length), "tau_s": float(cfg.control.tau),
           "N": int(cfg.control.N),
           "K_V_per_V": None if cd.K is None else np.asarray(cd.K).tolist(),
           "certificate": cd.summary(glossary=False)}
    Path(out).mkdir(parents=True, exist_ok=True)
    with open(Path(out) / CERTIFIED_FILE, "a", encoding="utf-8") as f:
        f.write(json.dumps(row, default=float) + "\n")


def _on_the_mesh(cfg: Config, stage: str) -> tuple[Config, str]:
    """A continuous candidate with its patch edges moved onto the FE mesh's element
    boundaries (:func:`snap_to_mesh`, edges sharp: no partly covered element is
    certified), and its stage words; unchanged (and said) where that cannot be."""
    pa, beam = cfg.patches, cfg.beam
    m = pa.n_actuators
    snapped = snap_to_mesh(np.asarray(pa.centres), float(pa.length), beam.n_elements,
                           float(beam.length))
    if snapped is None:
        return cfg, stage + " (patches not a whole number of elements: not snapped)"
    patches = dataclasses.replace(pa, actuator_centres=snapped[:m],
                                  sensor_centres=snapped[m:], smoothing=0.0)
    return dataclasses.replace(cfg, patches=patches), stage + " -> edges on the mesh"


def _search_words(problem, settings, rank: int, where: str, moves: str, jumps: str) -> str:
    """The line a local search starts with: its moves, jumps and scoring, in words."""
    return (f"local search{where} around start {rank + 1} (by loss): up to "
            f"{settings.local_rounds} rounds of {moves}, swaps and N +- 1"
            + (f", then up to {settings.local_jumps} rounds of jumps ({jumps})"
               if settings.local_jumps else "")
            + f", every neighbour {_scored_words(problem)} ...")


def _mesh_search(problem, solve, settings, params, cfg, N, stage, nu, n_max, progress,
                 rank):
    """The mesh local search (:func:`mesh_local_search`) around one snapped continuous
    candidate ``cfg`` (its start is that design on the mesh, so its answer is never
    worse). Returns (centres, N, stage, evaluations)."""
    _say(progress, _search_words(
        problem, settings, rank, " on the mesh",
        f"shifts (a patch by up to {settings.local_reach} elements)",
        "a patch anywhere on the mesh"))
    tl = time.perf_counter()
    c0 = np.asarray(cfg.patches.centres)
    with Heartbeat("local search on the mesh", enabled=progress):
        c2, N2, l2, ev = mesh_local_search(solve, problem, params, c0, N, nu, n_max,
                                           settings.local_rounds, settings.local_reach,
                                           settings.local_jumps)
    _say(progress, f"local search on the mesh: {ev} designs in "
         f"{time.perf_counter() - tl:.0f} s, search loss {l2:.4g}")
    moved = not (N2 == N and np.array_equal(c2, c0))
    return c2, N2, stage + (" -> local search on the mesh" if moved else ""), ev


def _element_search(problem, solve, settings, params, act, sen, N, stage, nu, n_max,
                    progress, rank):
    """The element local search (:func:`local_search`) around one rounded layout (its
    start, so its answer is never worse). Returns (act, sen, N, stage, evaluations,
    runner-ups): ``settings.certify_top - 1`` more designs it met, ``[(act, sen, N)]``,
    candidates too - the best at each other N first (best first), then the next best:
    their search losses are within a fraction of a per cent of its best, and the exact
    limit ranks N otherwise (on 40 elements a design at N = 7 certified 0.3 % above its
    search loss, one at N = 8 0.15 %, CMA-ES's at N = 10 0.1 %)."""
    _say(progress, _search_words(
        problem, settings, rank, "",
        f"moves (a patch to a free element within {settings.local_reach})",
        "a patch to any free element"))
    tl = time.perf_counter()
    seen = {}
    with Heartbeat("local search", enabled=progress):
        a2, s2, N2, l2, ev = local_search(solve, problem, params, act, sen, N, nu, n_max,
                                          settings.local_rounds, settings.local_reach,
                                          settings.local_jumps, seen)
    _say(progress, f"local search: {ev} designs in {time.perf_counter() - tl:.0f} s"
         f", best actuators {a2} / sensors {s2}, N = {N2}, search loss {l2:.4g} "
         "(the voltage limit a penalty; certification enforces it exactly)")
    moved = (a2, s2, N2) != (act, sen, N)
    best = (_frozen((a2, s2)), N2)
    ranked = sorted((v, k) for k, v in seen.items() if k != best and np.isfinite(v))
    per_N = {}
    for v, (st, n) in ranked:
        if n != N2:
            per_N.setdefault(n, (v, (st, n)))
    first = sorted(per_N.values())
    ranked = first + [r for r in ranked if r not in first]
    runners = [(list(st[0]), list(st[1]), n)
               for _, (st, n) in ranked[:max(settings.certify_top - 1, 0)]]
    return a2, s2, N2, stage + (" -> local search" if moved else ""), ev, runners


def _on_the_mesh_losses(solve, designs):
    """The search loss of each discrete candidate as it will be built - its patches on
    the mesh, not the relaxed or continuous design the gradient ended at (on 40 elements
    the relaxed loss was up to 2 % below the rounded layout's, and it outranked the local
    search's better layout) - its gain solved from the gradient's and from K = 0, the
    lower kept: one batched call. ``designs``: [(params, N, K)]. Returns (losses, Ks,
    evaluations)."""
    if not designs:
        return np.zeros(0), [], 0
    params = stack([d[0] for d in designs for _ in range(2)])
    Ns = np.asarray([d[1] for d in designs for _ in range(2)])
    K0 = np.stack([k for d in designs for k in (np.asarray(d[2]), np.zeros_like(d[2]))])
    loss, K = solve(params, Ns, K0)
    loss = np.where(np.isfinite(loss), loss, np.inf).reshape(-1, 2)
    pick = np.argmin(loss, axis=1)
    return (loss[np.arange(len(designs)), pick],
            [K[2 * j + k] for j, k in enumerate(pick)], 2 * len(designs))


def _discrete_candidates(problem, solve, settings, params, N, K, final, origin, nu, n_max,
                         progress, local_starts: int = 1, centres: bool = False):
    """Each live start's answer as a discrete candidate - its patches on the mesh
    (element-sized: a rounded layout; else edges on element boundaries), the best
    ``local_starts`` starts searched locally from there - ranked by its loss on the
    mesh (:func:`_on_the_mesh_losses`): a list of (loss, key, start, config, K, stage),
    best first, one per distinct design, and the evaluations spent (``centres``:
    whether the gradient phase moved them, for the stage words)."""
    base = problem.base
    m = base.patches.n_actuators
    order = [int(i) for i in np.argsort(final, kind="stable") if np.isfinite(final[i])]
    found, evaluations = [], 0
    for rank, i in enumerate(order):
        pi, Ni, Ki = take(params, i), int(N[i]), np.asarray(K[i])
        stage = f"{origin[i]} -> gradient ({_trained_words(centres, problem.lmi_route)})"
        search = rank < local_starts and settings.local_rounds
        if not problem.element_sized:
            cfg, stage = _on_the_mesh(problem.config(pi, N=Ni), stage)
            c = np.asarray(cfg.patches.centres)
            if search and stage.endswith("edges on the mesh"):
                c, Ni, stage, ev = _mesh_search(problem, solve, settings, pi, cfg, Ni,
                                                stage, nu, n_max, progress, rank)
                evaluations += ev
            pm = problem.at_centres(pi, c[:m], c[m:])
            patches = dataclasses.replace(cfg.patches, actuator_centres=c[:m],
                                          sensor_centres=c[m:])
            cfg = dataclasses.replace(cfg, patches=patches,
                                      control=dataclasses.replace(cfg.control, N=Ni))
            key = (tuple(np.round(c, 12)), Ni, round(float(cfg.control.tau), 12))
        else:
            both = snap_layout(np.asarray(problem.config(pi, N=Ni).patches.centres),
                               base.beam.n_elements, float(base.beam.length))
            act, sen = sorted(both[:m]), sorted(both[m:])
            if search:
                act, sen, Ni, stage, ev, runners = _element_search(
                    problem, solve, settings, pi, act, sen, Ni, stage, nu, n_max,
                    progress, rank)
                evaluations += ev
                for k, (a_, s_, n_) in enumerate(runners):
                    c_ = problem.layout_config(pi, a_, s_, N=n_)
                    found.append(((tuple(a_), tuple(s_), n_,
                                   round(float(c_.control.tau), 12)), i, c_,
                                  f"{stage} (its runner-up #{k + 1})",
                                  (problem.at_layout(pi, a_, s_), n_, Ki)))
            pm = problem.at_layout(pi, act, sen)
            cfg = problem.layout_config(pi, act, sen, N=Ni)
            key = (tuple(act), tuple(sen), Ni, round(float(cfg.control.tau), 12))
        found.append((key, i, cfg, stage, (pm, Ni, Ki)))
    losses, Ks, ev = _on_the_mesh_losses(solve, [f[4] for f in found])
    evaluations += ev
    cands = sorted(((float(sl), key, i, cfg, Kj, stage) for (key, i, cfg, stage, _), sl, Kj
                    in zip(found, losses, Ks, strict=True)), key=lambda c: c[0])
    seen, chosen = set(), []
    for c in cands:
        if c[1] not in seen:
            seen.add(c[1])
            chosen.append(c)
    return chosen, evaluations


def _certify_candidates(problem, chosen, settings, progress, extra=(), out=None,
                        run_key: str = ""):
    """Certify the best ``settings.certify_top`` candidates (and ``extra`` ones not among
    them) with their gains as the solver's start (from K = 0 where a candidate carries
    none: ``K`` None); the winner again from K = 0 and the
    LMI gain. Each is appended to ``out/certified.jsonl`` as it is done. Returns
    (ranked [(CertifiedDesign, start, loss, stage)], winner tuple or None)."""
    certified = []
    top = chosen[:settings.certify_top]
    top += [c for c in extra if c[1] not in {t[1] for t in top}]
    for k, (sl, _, i, cfg, Ki, stage) in enumerate(top):
        tc = time.perf_counter()
        _say(progress, f"certifying candidate {k + 1}/{len(top)} ({stage}; "
             f"{_design_words(cfg)}): exact voltage limit on every arrival phase, reduced "
             "and full-order loops ...")
        with Heartbeat(f"certifying candidate {k + 1}/{len(top)}", enabled=progress):
            # the LMI route: the POF LMI at this fixed point (its poles), that gain; a
            # candidate without a gain from K = 0 (the brute force's best, as the brute
            # force solved it: the bar certify_brute_force reports, not a second one)
            if problem.lmi_route:
                cd = problem.certify(cfg)
            else:
                cd = problem.certify(problem.deployed(cfg), Ki,
                                     routes=("zero",) if Ki is None else ("given",))
        certified.append((cd, i, sl, stage))
        _record_certified(out, run_key, k + 1, stage, cd)
        why = "" if cd.certified or not cd.reasons else (
            f": {cd.reasons[0]}" + (f" (and {len(cd.reasons) - 1} more)"
                                    if len(cd.reasons) > 1 else ""))
        loss = "n/a" if cd.loss is None else f"{cd.loss:.4g}"
        _say(progress, f"  {'certified' if cd.certified else 'not certified'}{why}; loss "
             f"{loss} (search loss {sl:.4g}; the limit exact, the penalty left out) "
             f"({time.perf_counter() - tc:.0f} s)")
    ok = sorted([c for c in certified if c[0].certified], key=lambda c: c[0].loss)
    if ok and settings.recertify_winner and not problem.lmi_route:
        # the winner again from the gain solver's other starts (K = 0, the LMI gain; its
        # own start was certified above and is not solved twice): the better is kept and
        # each start is reported
        cd0, i0, sl0, st0 = ok[0]
        _say(progress, "certifying the winner again from K = 0 and from the LMI gain ...")
        with Heartbeat("certifying the winner again", enabled=progress):
            cd = problem.certify(cd0.config, routes=("zero", "lmi"))
        _record_certified(out, run_key, len(top) + 1,
                          st0 + " -> gain re-solved from every start", cd)
        if cd.certified and cd.loss < cd0.loss:
            cd = dataclasses.replace(cd, gain_starts={**(cd0.gain_starts or {}),
                                                      **(cd.gain_starts or {})})
            ok[0] = (cd, i0, sl0, st0 + " -> gain re-solved from every start")
            certified.append(ok[0])
        elif cd.gain_starts:
            # the optimizer's gain stays; every start's result is reported beside it
            kept = dataclasses.replace(cd0, gain_starts={**cd.gain_starts,
                                                         **(cd0.gain_starts or {})})
            certified = [(kept, *c[1:]) if c[0] is cd0 else c for c in certified]
            ok[0] = (kept, i0, sl0, st0)
    ranked = sorted(certified, key=lambda c: c[0].loss)
    return ranked, (ok[0] if ok else None)


@dataclasses.dataclass
class _Run:
    """The gradient phase's state (host side, mutated step by step; checkpointed)."""

    params: DesignParams
    opt_state: object
    N: np.ndarray
    K: jnp.ndarray
    history: np.ndarray
    N_hist: np.ndarray
    best_loss: np.ndarray
    best_params: DesignParams
    best_N: np.ndarray
    frozen: np.ndarray
    step: int = 0
    evaluations: int = 0
    stopped: str | None = None

    @property
    def starts(self) -> int:
        return int(np.shape(self.N)[0])


def _initial_starts(problem: DesignProblem, settings: OptimizeSettings, solve, nu: int,
                    n_max: int, out, h: str, progress: bool, executor=None):
    """Stage 1: the starts - the brute force's best layouts where it is feasible, else the
    base design and the best of a random screen (both on ``executor`` where given).
    Returns ``(params, N, K, origin, solves counted in the budget, brute-force record or
    None)``."""
    base, S, N0 = problem.base, settings.starts, int(problem.base.control.N)
    pa, n_cells = base.patches, problem.cells
    # counted before they are listed: 4 + 4 patches on 40 elements are 5.4e9 layouts;
    # on a grid of patch-long cells (a fine mesh) the brute force seeds the continuous
    # search from the best cell layouts
    n_layouts = (math.comb(n_cells, pa.n_actuators)
                 * math.comb(n_cells - pa.n_actuators, pa.n_sensors)
                 if n_cells >= pa.n_actuators + pa.n_sensors else 0)
    layouts = problem.layouts() if 0 < n_layouts <= settings.exhaustive_max else []
    if layouts:
        brute = brute_force(problem, N0, block=settings.block, progress=progress,
                            partial=None if out is None else out / BRUTE_FORCE_FILE, key=h,
                            executor=executor)
        a, s_ = brute["layouts"][0]
        _say(progress, f"brute force: best layout actuators {list(a)} / sensors {list(s_)},"
             f" search loss {brute['losses'][0]:.4g} ({brute['seconds']:.0f} s)")
        p0 = problem.params()
        chosen = brute["layouts"][:S]
        params = stack([problem.at_layout(p0, a, s_) for a, s_ in chosen])
        origin = [f"brute force #{k + 1}" for k in range(len(chosen))]
        # the starts' solves are counted in the brute force's own figures
        return (params, np.full(len(chosen), N0), jnp.asarray(brute["K"][:len(chosen)]),
                origin, 0, brute)
    said = _starts_words(S, settings.screen, problem.element_sized, _scored_words(problem))
    _say(progress, f"gains of {said} ...")
    ts = time.perf_counter()
    screen_solve = solve if executor is None else solved_evaluator(
        problem, settings.block, executor)
    params, N, K, origin, start_solves, screen = _screened_starts(
        problem, screen_solve, S, nu, n_max, settings)   # the starts' gains: in the budget
    if screen is not None:
        screen["seconds"] = time.perf_counter() - ts
        _say(progress, f"screen: {screen['designs']} {screen['kind']} in "
             f"{screen['seconds']:.0f} s, best loss {screen['best_loss']:.4g} (the "
             f"base design's {screen['base_loss']:.4g})")
    brute = None
    if n_layouts:
        brute = {"kind": "random", "note": (
            f"{n_layouts} layouts: more than exhaustive_max = "
            f"{settings.exhaustive_max}" if settings.exhaustive_max else
            f"off (--no-exhaustive; {n_layouts} layouts)")
            + f"; the starts are {said} (seeded), on the optimizer's budget",
            "screen": screen}
    return params, N, K, origin, start_solves, brute


def _new_run(params, N, K, opt, settings: OptimizeSettings, evaluations: int) -> _Run:
    """The gradient phase's state before its first step."""
    S = int(np.shape(N)[0])
    with optax_promotion():
        opt_state = opt.init(params)
    return _Run(params=params, opt_state=opt_state, N=N, K=K,
                history=np.full((S, settings.steps), np.nan),
                N_hist=np.zeros((S, settings.steps), dtype=int),
                best_loss=np.full(S, np.inf), best_params=params, best_N=N.copy(),
                frozen=np.zeros(S, dtype=bool), evaluations=evaluations)


def _resume_run(run: _Run, out, h: str, settings: OptimizeSettings) -> None:
    """``run`` continued from the checkpoint in ``out`` (same run hash); a run stopped in
    the brute force has none yet (its finished layouts were read back from
    ``brute_force.npz``): the gradient phase then starts from its first step."""
    if out is None:
        raise JBeamError("--resume needs an output directory with a checkpoint")
    if not (Path(out) / "checkpoint.json").exists() and (Path(out) / BRUTE_FORCE_FILE).exists():
        return
    meta, arrays = _load_checkpoint(out, h, like={"p": run.params, "bp": run.params,
                                                  "o": run.opt_state}, starts=run.starts,
                                    steps=settings.steps)
    unflat = lambda tree, prefix: jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(tree),
        [jnp.asarray(arrays[f"{prefix}{i}"])
         for i in range(len(jax.tree_util.tree_leaves(tree)))])
    run.params, run.best_params = unflat(run.params, "p"), unflat(run.params, "bp")
    run.opt_state = unflat(run.opt_state, "o")
    run.N, run.best_N = arrays["N"], arrays["best_N"]
    run.history, run.N_hist = arrays["history"], arrays["N_hist"]
    run.best_loss, run.frozen = arrays["best_loss"], arrays["frozen"]
    if "K" in arrays and np.shape(arrays["K"]) == np.shape(run.K):
        run.K = jnp.asarray(arrays["K"])
    run.step, run.evaluations, run.stopped = meta["step"], meta["evaluations"], meta["stopped"]


def _checkpoint(run: _Run, out, h: str) -> None:
    """Write ``run`` to ``out``'s checkpoint (nothing without ``out``)."""
    if out is None:
        return
    arrays = {"N": run.N, "best_N": run.best_N, "history": run.history,
              "N_hist": run.N_hist, "best_loss": run.best_loss, "frozen": run.frozen,
              "K": np.asarray(run.K)}
    for prefix, tree in (("p", run.params), ("bp", run.best_params), ("o", run.opt_state)):
        for i, leaf in enumerate(jax.tree_util.tree_leaves(tree)):
            arrays[f"{prefix}{i}"] = np.asarray(leaf)
    _save_checkpoint(out, {"hash": h, "step": run.step, "evaluations": run.evaluations,
                           "stopped": run.stopped}, arrays)


def _rows(mask, like):
    """A (S,) mask broadcast against a batched leaf ``like``."""
    return mask.reshape((-1,) + (1,) * (like.ndim - 1))


def _gradient_step(run: _Run, pr_step: DesignProblem, opt, train: DesignParams, solve,
                   envelope) -> bool:
    """One Adam step of every live start at its held deployed gain, then the gain
    re-optimized at the new design; False when every start has gone non-finite."""
    S = run.starts
    loss, grad = envelope(run.params, run.N, run.K, pr_step)
    run.evaluations += S
    finite = np.isfinite(loss) & np.all(np.stack([
        np.all(np.isfinite(np.asarray(g).reshape(S, -1)), axis=1)
        for g in jax.tree_util.tree_leaves(grad)]), axis=0)
    run.frozen |= ~finite
    if run.frozen.all():
        run.stopped = f"every start gave a non-finite loss or gradient by step {run.step}"
        return False
    run.history[:, run.step] = np.where(run.frozen, np.nan, loss)
    run.N_hist[:, run.step] = run.N
    better = ~run.frozen & (loss < run.best_loss)
    run.best_loss = np.where(better, loss, run.best_loss)
    run.best_N = np.where(better, run.N, run.best_N)
    run.best_params = jax.tree_util.tree_map(
        lambda b, p: jnp.where(_rows(better, p), p, b), run.best_params, run.params)
    grad = jax.tree_util.tree_map(
        lambda g, on: jnp.where(_rows(run.frozen, g) | (not on), 0.0, g), grad, train)
    with optax_promotion():
        updates, run.opt_state = opt.update(grad, run.opt_state, run.params)
        run.params = optax.apply_updates(run.params, updates)
    # the deployed gain follows the design: re-optimized, warm-started
    run.K = jnp.asarray(solve(run.params, run.N, run.K, pr_step, stages=(1.0,))[1])
    run.evaluations += S
    run.step += 1
    return True


def _move_N(run: _Run, pr_step: DesignProblem, solve, envelope, nu: int, n_max: int) -> None:
    """Each start's N moved by -1, 0 or +1, whichever gives the lowest loss."""
    trial = [np.clip(run.N + d, nu, n_max) for d in (-1, 1)]
    solved = [solve(run.params, t, run.K, pr_step, stages=(1.0,)) for t in trial]
    cur = envelope(run.params, run.N, run.K, pr_step)[0]
    run.evaluations += 3 * run.starts
    losses = np.stack([cur] + [np.where(np.isfinite(t[0]), t[0], np.inf) for t in solved])
    choice = np.argmin(losses, axis=0)
    run.N = np.choose(choice, [run.N] + trial)
    run.K = jnp.asarray(np.choose(choice[:, None, None],
                                  [np.asarray(run.K)] + [t[1] for t in solved]))


def _gradient_phase(run: _Run, problem: DesignProblem, settings: OptimizeSettings, opt,
                    solve, envelope, nu: int, n_max: int, out, h: str, progress: bool,
                    t0: float, _stop_after: int | None, centres: bool = True) -> None:
    """Stage 2: the gradient steps, checkpointed; Ctrl-C / SIGTERM take effect at a
    step's end, after a checkpoint (:class:`InterruptedRun`). ``centres``: the patch
    centres are trained too (:func:`trains_centres`)."""
    # what the gradient trains: tau always; the centres unless the brute force has seen
    # every layout; the poles on the LMI route only (they do not enter the deployed
    # gain's cost)
    lmi = problem.lmi_route
    train = DesignParams(actuator=centres, sensor=centres,
                         damping=lmi, log_tau=True, frequency=lmi)
    relaxed = _relaxed(problem, settings) if centres else problem
    done_here = 0
    signals = _DeferredSignals(progress)       # Ctrl-C / SIGTERM wait for the step's end
    bar = ProgressLine()
    if progress and run.step < settings.steps:
        what = ("the centres, " if centres else "") + ("the poles, " if lmi else "") + (
            "tau" + (" (element-sized patches through their relaxed coverage, rounded to "
                     "elements at the end)" if centres and problem.element_sized else ""))
        how = ("the paper's route: the loss and its gradient at the least-norm surrogate "
               "gain of G at the poles, the LMI solved at the answers" if lmi else
               "each step's gradient at the held deployed gain, then the gain "
               "re-optimized")
        print(f"gradient phase: {run.starts} starts x {settings.steps} steps (Adam on "
              f"{what}, N by +-1 trials; {how}). The loss "
              "carries the voltage penalty, its weight grown from "
              f"{settings.voltage_continuation:g} of its final value to all of it over the "
              "steps: it can rise from one step to the next", file=sys.stderr, flush=True)
    try:
        while run.step < settings.steps and run.stopped is None:
            frac = run.step / max(settings.steps - 1, 1)
            pr_step = relaxed.with_weights(
                voltage_weight=float(problem.weights.voltage_weight)
                * settings.voltage_continuation ** (1 - frac))
            with Heartbeat(f"gradient phase: step {run.step + 1}"
                           + (" (the first compiles)" if done_here == 0 else ""),
                           enabled=progress):
                moved = _gradient_step(run, pr_step, opt, train, solve, envelope)
            if not moved:
                break
            done_here += 1
            if run.step % settings.n_every == 0 and run.step < settings.steps:
                with Heartbeat("gradient phase: N +- 1 trials", enabled=progress):
                    _move_N(run, pr_step, solve, envelope, nu, n_max)
            if progress:
                bar.update(_bar_line(run.history, run.step, settings.steps,
                                     settings.voltage_continuation ** (1 - frac),
                                     time.perf_counter() - t0),
                           final=run.step == settings.steps)
            if run.step % settings.checkpoint_every == 0:
                _checkpoint(run, out, h)
            if (_stop_after is not None and done_here >= _stop_after) or signals.pending:
                _checkpoint(run, out, h)
                raise KeyboardInterrupt
    except KeyboardInterrupt:
        _checkpoint(run, out, h)
        bar.close()
        raise InterruptedRun(
            f"interrupted at step {run.step}/{settings.steps}; the checkpoint is in {out}; "
            "rerun the same command with --resume to continue" if out is not None else
            f"interrupted at step {run.step}/{settings.steps} (no --out: nothing saved)"
        ) from None
    finally:
        signals.restore()
    _checkpoint(run, out, h)
    bar.close()


def _relaxed(problem: DesignProblem, settings: OptimizeSettings) -> DesignProblem:
    """The problem the gradient phase moves the centres on: the patch edges smoothed
    by ``settings.relaxed_smoothing`` element lengths (a Gaussian, :func:`~jbeam.model.
    assembly.patch_coverage`; 0: the exact coverage). The rounding, the local search
    and certification use the exact problem."""
    if not settings.relaxed_smoothing:
        return problem
    sigma = settings.relaxed_smoothing * float(problem.base.beam.element_length)
    patches = dataclasses.replace(problem.base.patches, smoothing=sigma)
    return dataclasses.replace(problem, base=dataclasses.replace(problem.base,
                                                                 patches=patches))


def _final_designs(run: _Run):
    """``(params, N, loss)`` each start ends with: the losses of a continuation are not
    comparable across steps, so a live start's answer is where it ended; a frozen one
    keeps its last finite design."""
    live = ~run.frozen
    params = jax.tree_util.tree_map(lambda b, p: jnp.where(_rows(live, p), p, b),
                                    run.best_params, run.params)
    final = np.where(run.frozen, np.inf, run.history[:, max(run.step - 1, 0)])
    return params, np.where(live, run.N, run.best_N), final


def _brute_force_candidate(problem: DesignProblem, brute, settings: OptimizeSettings):
    """The brute force's best layout as it stands (base tau and N), a candidate too, its
    gain solved from K = 0 as the brute force's was (no gain given): the answer is never
    worse than the optimizer's own first stage."""
    if brute is None or brute.get("kind") != "exhaustive" or not settings.certify_top:
        return []
    N0 = int(problem.base.control.N)
    a, s_ = (list(map(int, x)) for x in brute["layouts"][0])
    cfg0 = problem.layout_config(problem.params(), a, s_, N=N0)
    return [(float(brute["losses"][0]),
             (tuple(a), tuple(s_), N0, round(float(cfg0.control.tau), 12)), 0, cfg0,
             None, BRUTE_BEST_STAGE)]


def _warm_up(problem: DesignProblem, settings: OptimizeSettings):
    """A background thread that runs, once, what the later stages compile - the gradient
    phase's envelope gradient on a block of the base design and a certification (the
    candidates' route) of a layout near the limit (actuators on the first cells, the
    sensors beside them; the base design where there is no layout grid) - while the
    first stage (the brute force or the screen) computes, so that those compilations
    overlap it: on two cores a cold
    ``jbeam optimize`` compiled for ~20 s after its brute force. The results are thrown
    away (nothing a later stage reads comes from this thread; the compiled code is the
    same whichever thread compiles it), and an error here is left to the stage that
    meets it. Returns the started thread, or None where nothing is certified."""
    if not settings.certify_top:
        return None

    def work():
        try:
            b, m = settings.block, problem.base.patches.n_actuators
            params = stack([problem.params()] * b)
            N = np.full(b, int(problem.base.control.N))
            K = jnp.zeros((b, problem.space.n_max * m, problem.base.patches.n_sensors))
            problem.value_and_grad(params, N, K, block=b)
            p_ = problem.base.patches.n_sensors
            # actuators at the clamp, the sensors beside them: near the limit as good
            # designs are, so the barrier's active set has their padded size (the paper's
            # layout, far inside it, padded smaller: another compilation)
            cfg = (problem.layout(list(range(1, m + 1)), list(range(m + 1, m + p_ + 1)))
                   if problem.cells >= m + p_ else problem.config(problem.params()))
            if problem.lmi_route:
                problem.certify(cfg)
            else:
                problem.certify(problem.deployed(cfg), routes=("zero",))
        except Exception:       # noqa: BLE001 - the stage that meets it reports it
            pass

    thread = threading.Thread(target=work, name="jbeam-warm-up", daemon=True)
    thread.start()
    return thread


def optimize(base: Config, *, weights: LossWeights | None = None,
             settings: OptimizeSettings = OptimizeSettings(), out: str | Path | None = None,
             resume: bool = False, progress: bool = True, executor=None,
             warm_up: bool = True, _stop_after: int | None = None) -> OptimizeResult:
    """Optimize placement, tau and N from many starts; certify the best (module doc).

    The stages, in order: the starts (:func:`_initial_starts`: brute force or screen),
    the gradient phase (:func:`_gradient_phase`), the discrete local search
    (:func:`_discrete_candidates`) and certification (:func:`_certify_candidates`).

    Args:
        base: the reference design (its layout is the first start; its open-loop tip
            energy is the loss's reference unless ``weights`` are given).
        weights: loss weights (default :func:`~jbeam.design.objective.calibrated_weights`).
        settings: :class:`OptimizeSettings`.
        out: directory for the checkpoint (None: no checkpoints).
        resume: continue from ``out``'s checkpoint.
        progress: progress on stderr (a bar for the gradient phase, a line per stage).
        executor: where the brute force's and the random screen's batches run (any
            ``concurrent.futures.Executor``; on a cluster a dask
            ``distributed.Client(address).get_executor()``, the ``distributed`` extra);
            None: this process. The results are the same.
        warm_up: compile the later stages in a background thread while the first
            computes (:func:`_warm_up`); the results are the same.

    Raises:
        InterruptedRun: on SIGINT, after writing the checkpoint.
    """
    t0 = time.perf_counter()
    n_max = settings.n_max if settings.n_max is not None else int(base.control.N)
    problem = DesignProblem.from_config(base, weights=weights,
                                        tau_bounds=settings.tau_bounds, n_max=n_max)
    nu = delta_controllability_index(build_state_space(base), float(base.control.tau),
                                     int(base.control.N))
    if n_max < nu:
        raise ValueError(f"n_max={n_max}: must be >= the controllability index nu={nu}")
    h = run_hash(base, problem.weights, problem.space, settings)
    out = Path(out) if out is not None else None
    opt = optax.adam(optax.cosine_decay_schedule(
        settings.learning_rate, settings.steps, alpha=settings.learning_rate_final))
    solve = solved_evaluator(problem, settings.block)
    envelope = envelope_evaluator(problem, settings.block)
    warming = _warm_up(problem, settings) if warm_up else None
    params, N, K, origin, start_solves, brute = _initial_starts(
        problem, settings, solve, nu, n_max, out, h, progress, executor)
    run = _new_run(params, N, K, opt, settings, start_solves)
    if resume:
        _resume_run(run, out, h, settings)
    centres = trains_centres(problem, brute)
    _gradient_phase(run, problem, settings, opt, solve, envelope, nu, n_max, out, h,
                    progress, t0, _stop_after, centres)
    best_params, best_N, final = _final_designs(run)
    # the local search explores layouts around the best start (settings.local_starts)
    local_starts = settings.local_starts or 1
    chosen, ev = _discrete_candidates(problem, solve, settings, best_params, best_N, run.K,
                                      final, origin, nu, n_max, progress, local_starts,
                                      centres)
    run.evaluations += ev
    if warming is not None:
        warming.join()
    ranked, win = _certify_candidates(problem, chosen, settings, progress,
                                      _brute_force_candidate(problem, brute, settings),
                                      out=out, run_key=h)
    return OptimizeResult(best=win[0] if win else None, candidates=[c[0] for c in ranked],
                          history=run.history, N_history=run.N_hist,
                          winner=win[1] if win else None, space=problem.space,
                          weights=problem.weights, settings=settings, nu=int(nu),
                          evaluations=int(run.evaluations), stopped=run.stopped,
                          seconds=time.perf_counter() - t0, evaluate=solve,
                          provenance=[c[3] for c in ranked],
                          search_losses=[float(c[2]) for c in ranked],
                          brute_force=_brute_summary(brute, base), problem=problem)
