"""Batched design sweeps: jit/vmap, chunking, sharding over devices, LMIs in an executor.

* **What a sweep ranks by** is what a user ranks by: the cost certification reports
  (:func:`design_terms` ``cost`` = quadratic + overlap + barrier; with
  ``[disturbance] timing = "any"``, the default, the phase-averaged cost of SPEC §16)
  with the *deployed* gain of ``[control] gain``: ``"optimal"`` - K optimized on the cost
  from K = 0 by the batched L-BFGS of :mod:`jbeam.design.gains` (the optimizer's brute
  force; certification adds the exact-limit polish) - or ``"lmi"`` - the POF LMI per
  design (:func:`lmi_gains`, host), then the batched cost. ``gain="surrogate"`` (the
  paper's least-norm gradient-path K) stays available for studies and benchmarks.
* :func:`evaluate_designs` runs the whole pipeline (FE -> modes -> state space ->
  discretise -> gain -> closed-loop cost) over a batch of
  :class:`~jbeam.design.objective.DesignParams` with ``jax.jit(jax.vmap(...))``, in chunks of
  ``chunk_size`` (memory stays bounded for any batch size). With more than one device,
  each chunk is sharded over a 1-D ``Mesh`` of all (global) devices along the batch axis
  (``NamedSharding(mesh, P("designs"))``). Under ``jax.distributed`` (one process per
  host) every process contributes only its own rows of each chunk
  (``jax.make_array_from_process_local_data``) and the outputs are gathered to every
  process with ``multihost_utils.process_allgather``; the same code runs on one CPU,
  several GPUs/TPUs, or several hosts.
* **The CPU hang (PITFALLS 10, 14), diagnosed.** With jaxlib 0.10.x on CPU, a
  ``jit(vmap)`` of the pipeline over more than ~128 designs can deadlock: native stacks
  (gdb, ``thread apply all bt``) of the hung process show every XLA intra-op worker
  ("tf_XLAEigen", 2 on this machine) inside ``lapack_dtrsm_ffi`` ->
  ``jax::ParallelBatchMap`` -> ``BlockingCounter::Wait``: jaxlib's batched LAPACK
  kernels split a large batch into tasks on the same intra-op pool and block until they
  finish; when the thunk executor runs as many such calls concurrently as the pool has
  threads, nobody is left to run the tasks. ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=
  false`` does *not* cure it (measured: same hang, same stacks), nor does any other
  flag of this jaxlib; the public jax sources compile this parallel path out from 0.11.
  Small batched LAPACK calls make it rarer, not impossible: on a CPU backend with
  jaxlib < 0.11 the batch runs as ``lax.map`` of vmapped blocks of :data:`VMAP_BLOCK`
  designs (the sweeps never hung so, and it is as fast: the work per design is the
  same), elsewhere as one whole-batch vmap (:func:`needs_blocks` decides) - but the
  optimizer's vmapped blocks of 8 still hung in the same frames. The cure is the jaxlib:
  ``pyproject.toml`` excludes 0.10.x and 0.11.0, and 0.9.2 has no such split
  (:func:`jbeam.compilation_cache.deadlocking_jaxlib`; README, Troubleshooting).
* :func:`random_designs` draws buildable layouts only (:func:`random_layouts`: a direct
  construction, uniform over the layouts whose patches fit on the beam without overlap
  in the sense of :func:`jbeam.config.check_patch_layout` - touching is allowed), so a
  sweep's ``n_feasible`` counts designs that fail on physics, not on sampling; it
  encodes them with :func:`jbeam.design.objective.encode`, the inverse of the
  :func:`jbeam.design.objective.decode` the loss uses, in the same
  :class:`~jbeam.design.objective.DesignSpace` (one encoder/decoder pair: every design runs at
  the configured tau). :func:`how_drawn` says so in words (the sweep's table and JSON).
* :func:`feasibility_flags` marks what cannot be built - overlapping patches, a
  worst-phase peak voltage over the limit, a loop unstable on the design model or on the
  full-order FE model - and :func:`run_sweep` ranks the feasible designs first, and can
  certify its best rows (``certify_top``), with live progress for every stage.
* :func:`certify_designs` runs :func:`jbeam.design.certify.certify` (LMI design, cost
  certificate, voltage and full-order checks) on many fixed points through any
  ``concurrent.futures.Executor`` (a spawn-based process pool by default; pass a
  dask.distributed or Ray executor on a cluster).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import operator
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jbeam.config import Config
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design.certify import lmi_design
from jbeam.design.gains import LBFGS_ITERATIONS, PENALTY_STAGES, solve_gain_traced
from jbeam.design.objective import (
    DesignParams,
    DesignSpace,
    LossWeights,
    calibrated_weights,
    candidate_config,
    config_from_params,
    decode,
    default_space,
    design_loss,
    encode,
    pad_gain,
    smooth_spectral_radius,
)
from jbeam.design.problem import DesignProblem
from jbeam.errors import ConfigError, JBeamError
from jbeam.model.modal import reference_start
from jbeam.model.statespace import design_models, full_order_state_space
from jbeam.progress import ProgressLine, is_terminal

__all__ = ["random_designs", "random_layouts", "how_drawn", "LAYOUT_CLEARANCE",
           "DAMPING_RANGE", "evaluate_designs", "certify_designs", "batch_evaluator",
           "run_sweep", "centres_of", "design_terms", "feasibility_flags", "needs_blocks",
           "VMAP_BLOCK", "initialize_distributed", "lmi_gains", "GAIN_ROUTES", "default_threads",
           "FULL_ORDER_MAX_ELEMENTS"]


#: the gain routes of a sweep: the two deployed ones of ``[control] gain`` and the
#: paper's gradient-path surrogate (a study route, not what is built)
GAIN_ROUTES = ("optimal", "lmi", "surrogate")

#: the full-order stability flag is on by default up to this many elements (its dense
#: eigh of 3 n_el DOFs per design would dominate a large mesh's sweep)
FULL_ORDER_MAX_ELEMENTS = 64


#: chunk size of the optimal-gain route in :func:`run_sweep` (~0.1-0.4 s per design on
#: a 2-core CPU: the progress bar moves every chunk; the per-chunk overhead is nil)
OPTIMAL_CHUNK = 64


def _route(base: Config, gain: str | None) -> str:
    gain = base.control.gain if gain is None else gain
    if gain not in GAIN_ROUTES:
        raise ValueError(f"gain={gain!r}: must be one of {', '.join(GAIN_ROUTES)}")
    return gain


def _full_order_default(base: Config, full_order: bool | None) -> bool:
    return (base.beam.n_elements <= FULL_ORDER_MAX_ELEMENTS if full_order is None
            else bool(full_order))


def design_terms(params: DesignParams, base: Config, weights: LossWeights,
                 space: DesignSpace | None = None, *, gain: str = "surrogate", K=None,
                 full_order: bool = False, modal_start=None) -> dict:
    """The loss terms of one design with the gain of route ``gain`` (traceable).

    Args:
        params: one design, encoded in ``space`` (default
            :func:`~jbeam.design.objective.default_space` of ``base``, as in
            :func:`random_designs`).
        gain: ``"optimal"`` - K optimized on the cost from K = 0 by
            :func:`jbeam.design.gains.solve_gain_traced` (the batched L-BFGS of the
            optimizer's brute force, before certification's exact-limit polish);
            ``"lmi"`` - the given ``K`` (the POF LMI's, :func:`lmi_gains`); ``"surrogate"``
            - the least-norm ``Gamma_N K = G`` of the paper's gradient path.
        K: (n_max m, p) gain [V/V] for ``gain="lmi"``.
        full_order: also close the loop around the full-order FE model (every mode, the
            configured amplifier) and return its smooth spectral-radius bound ``rho_full``.
        modal_start: optional warm start of the eigensolver
            (:func:`jbeam.model.modal.reference_start` of ``base``, which
            :func:`batch_evaluator` passes).

    Returns:
        :func:`jbeam.design.objective.closed_loop_loss`'s terms, ``tau``, ``N``, ``cost``
        (what designs are ranked by: ``quadratic + overlap + barrier``, the value
        :func:`jbeam.design.certify.certify` reports - the phase-averaged cost with
        ``[disturbance] timing = "any"`` - where the reduced loop is stable, else the
        loss), ``rho_full`` (NaN when not checked) and, except on the surrogate route,
        ``K``.
    """

    space = space or default_space(base)
    N = jnp.asarray(base.control.N)
    config, centres, _, _ = candidate_config(params, base, space)
    tau, patches = config.control.tau, config.patches
    if gain == "surrogate":
        aux = design_loss(params, base, weights, space=space, modal_start=modal_start)[1]
    elif gain == "lmi":
        if K is None:
            raise ValueError("gain='lmi' needs the LMI gain K (lmi_gains)")
        aux = design_loss(params, base, weights, space=space, K=K,
                          modal_start=modal_start)[1]
    elif gain == "optimal":

        _, ss, _ = DesignProblem(base=base, weights=weights, space=space,
                                 modal_start=modal_start).build(params)
        m, p = ss.B.shape[1], ss.C.shape[0]
        K, _, aux = solve_gain_traced(ss, tau, N, weights,
                                      jnp.zeros((space.n_max * m, p), ss.A.dtype), centres,
                                      patches.length, space.n_max,
                                      jnp.asarray(PENALTY_STAGES, ss.A.dtype),
                                      LBFGS_ITERATIONS)
        aux = {**aux, "tau": tau, "N": N}
    else:
        raise ValueError(f"gain={gain!r}: must be one of {', '.join(GAIN_ROUTES)}")
    stable = aux["rho"] < 1.0
    out = {**aux, "cost": jnp.where(stable, aux["quadratic"] + aux["overlap"]
                                    + aux["barrier"], aux["loss"])}
    out["rho_full"] = jnp.full((), jnp.nan, aux["rho"].dtype)
    if K is not None:
        out["K"] = K
        if full_order:

            full = full_order_state_space(config)
            r = full.omega.shape[0]
            sy = modal_sampled_systems(full.omega, full.zeta, full.B[r:], tau, N,
                                       n_max=space.n_max)
            rho_full = smooth_spectral_radius(sy.Phi_tau + sy.Gamma_N @ K @ full.C)
            out["rho_full"] = jnp.where(jnp.isfinite(rho_full), rho_full, jnp.inf)
    return out


def initialize_distributed(spec: str) -> str:
    """Start ``jax.distributed`` (one process per host) before any JAX computation.

    Args:
        spec: ``"env"`` (coordinator, process count and id from ``JAX_COORDINATOR_ADDRESS``,
            ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a detected cluster such as
            SLURM), or ``"HOST:PORT,NUM_PROCESSES,PROCESS_ID"``.

    Returns:
        ``spec`` (so that it can serve as an argparse ``type``).

    Raises:
        ValueError: a malformed spec.
    """
    if spec == "env":
        jax.distributed.initialize()
        return spec
    parts = spec.split(",")
    if len(parts) != 3 or ":" not in parts[0]:
        raise ValueError(f"--distributed {spec!r}: expected 'env' or "
                         "'HOST:PORT,NUM_PROCESSES,PROCESS_ID'")
    n, pid = int(parts[1]), int(parts[2])
    if not 0 <= pid < n:
        raise ValueError(f"--distributed {spec!r}: process id must lie in [0, {n})")
    jax.distributed.initialize(coordinator_address=parts[0], num_processes=n,
                               process_id=pid)
    return spec


#: the damping fractions :func:`random_designs` draws by default (uniform in this range)
DAMPING_RANGE = (0.02, 0.3)

#: clearance of the drawn layouts, relative to the centre range ``L - l_p``: between
#: neighbouring patches and from the ends of ``[l_p/2, L - l_p/2]``.
#: :func:`jbeam.design.objective.encode` clips centres to 1e-6 of that range inside it,
#: so with 2e-6 a drawn layout survives the encode -> decode round trip (float32 too)
#: still without overlap (0.4 um on the paper's beam: nothing physical)
LAYOUT_CLEARANCE = 2e-6


def random_layouts(base: Config, n: int, rng: np.random.Generator):
    """``n`` patch layouts of ``base``'s patch count and length that fit on the beam
    without overlap (host, NumPy; deterministic in the state of ``rng``).

    A direct construction, no rejection: the ``k = m + p`` patches of length ``l_p``
    sorted along the beam have centres ``x_i = a + y_(i) + (i - 1) (l_p + c)`` with
    ``y_(1) <= ... <= y_(k)`` the sorted values of ``k`` uniform draws in ``[0, S]``,
    ``S = (b - a) - (k - 1)(l_p + c)`` the free length, ``[a, b]`` the centre range
    ``[l_p/2, L - l_p/2]`` less ``c`` at each end and ``c`` = :data:`LAYOUT_CLEARANCE`
    ``(L - l_p)``; a random permutation then says which of the k places hold the
    actuators and which the sensors. The result is uniform over the non-overlapping
    layouts (what rejection sampling of uniform centres would give, without its
    rejections): every neighbour pair is at least ``l_p + c`` apart centre to centre, so
    no two patches overlap by :func:`jbeam.config.check_patch_layout`'s definition
    (touching edges allowed; :func:`feasibility_flags`' ``"overlap"``).

    Returns:
        ``(actuator_centres (n, m), sensor_centres (n, p))`` [m].

    Raises:
        ConfigError: the patches cannot fit (``k l_p`` plus the clearances exceeds
            ``[beam].length``), naming ``[patches].length`` and the counts.
    """
    m, p = base.patches.n_actuators, base.patches.n_sensors
    k = m + p
    L, lp = float(base.beam.length), float(base.patches.length)
    lo, hi = lp / 2, L - lp / 2
    c = LAYOUT_CLEARANCE * (hi - lo)
    slack = (hi - lo - 2 * c) - (k - 1) * (lp + c)
    if not slack >= 0:
        r = LAYOUT_CLEARANCE
        lp_max = L * (1 - (k + 1) * r) / (k - (k + 1) * r)
        raise ConfigError(
            f"random designs: {m} actuator(s) + {p} sensor(s) of [patches].length = "
            f"{lp:.6g} m need {k * lp:.6g} m side by side, more than the "
            f"[beam].length = {L:.6g} m beam holds without overlap (with a clearance of "
            f"{LAYOUT_CLEARANCE:g} of the centre range): shorten [patches].length to at "
            f"most {lp_max:.6g} m or use fewer patches ([patches].n_actuators, "
            f"[patches].n_sensors)")
    y = np.sort(rng.uniform(0.0, slack, size=(n, k)), axis=1)
    x = lo + c + y + np.arange(k) * (lp + c)               # sorted, >= lp + c apart
    places = rng.permuted(np.broadcast_to(np.arange(k), (n, k)), axis=1)
    x = np.take_along_axis(x, places, axis=1)              # place of each patch
    return x[:, :m], x[:, m:]


def how_drawn(base: Config, damping_range=DAMPING_RANGE) -> str:
    """How :func:`random_designs` draws its designs, in words (the sweep's table and JSON)."""
    m, p = base.patches.n_actuators, base.patches.n_sensors
    lo_u, hi_u = damping_range
    return (f"layouts drawn without overlap (direct construction: {m} actuator(s) + {p} "
            f"sensor(s) of {float(base.patches.length) * 1e3:g} mm, uniform over the "
            f"layouts that fit on the {float(base.beam.length):g} m beam, touching "
            f"allowed), tau = {float(base.control.tau) * 1e3:g} ms (the configured), "
            f"damping fractions uniform in [{lo_u:g}, {hi_u:g}]")


def random_designs(base: Config, n: int, seed: int = 0, *, damping_range=DAMPING_RANGE,
                   space: DesignSpace | None = None) -> DesignParams:
    """``n`` random buildable designs around ``base``, at ``base``'s tau (deterministic
    in ``seed``).

    Layouts are :func:`random_layouts`: uniform over those whose ``m + p`` patches fit
    on the beam without overlap (a direct construction; every centre in
    ``[l_p/2, L - l_p/2]`` [m]); each mode's damping is ``zeta_open + (1 - zeta_open) u``
    with ``u`` uniform in ``damping_range`` (the fraction
    :func:`jbeam.design.objective.decode` returns; only the designed modes use it); tau
    is ``base.control.tau`` [s] (:func:`how_drawn` says this in words). Encoded with
    :func:`jbeam.design.objective.encode` in ``space`` (default
    :func:`~jbeam.design.objective.default_space` of ``base``): pass the same ``space`` to
    :func:`batch_evaluator` / :func:`evaluate_designs`.

    Returns:
        Batched :class:`DesignParams` (leading axis n).

    Raises:
        ConfigError: the patches cannot fit on the beam without overlap
            (:func:`random_layouts`).
    """
    if n < 1:
        raise ValueError(f"n_designs={n}: must be >= 1")
    lo_u, hi_u = damping_range
    if not 0 < lo_u <= hi_u < 1:
        raise ValueError(f"damping_range={damping_range!r}: need 0 < lo <= hi < 1 "
                         "(fractions of the way from the open-loop damping to 1)")
    random_layouts(base, 1, np.random.default_rng(0))     # cannot fit: say so first
    space = space or default_space(base)
    tau = float(base.control.tau)
    if not float(space.tau_min) <= tau <= float(space.tau_max):
        raise ValueError(f"tau={tau} s lies outside the design space's "
                         f"[{float(space.tau_min)}, {float(space.tau_max)}] s")
    rng = np.random.default_rng(seed)
    frac = rng.uniform(lo_u, hi_u, size=(n, base.n_modes))     # draw order: frac, layouts
    act, sen = random_layouts(base, n, rng)
    return encode(act, sen, np.full(n, tau), frac, base, space)


#: designs per vmapped block where :func:`needs_blocks` (jaxlib's batched LAPACK kernels
#: deadlock the XLA CPU intra-op pool for large batches; module docstring)
VMAP_BLOCK = 64


def needs_blocks() -> bool:
    """True on a CPU backend whose jaxlib (< 0.11) splits batched LAPACK calls over the
    intra-op pool and can deadlock (see the module docstring)."""
    import jaxlib

    major, minor = (int(x) for x in jaxlib.__version__.split(".")[:2])
    return jax.default_backend() == "cpu" and (major, minor) < (0, 11)


def batch_evaluator(base: Config, weights: LossWeights, *, block: int | None = -1,
                    space: DesignSpace | None = None, gain: str | None = None,
                    full_order: bool | None = None):
    """Jitted batch evaluation returning the terms of :func:`design_terms` per design
    (one compilation).

    Args:
        block: designs per vmapped block inside ``jax.lax.map(..., batch_size=block)``;
            ``None`` vmaps the whole batch; the default picks :data:`VMAP_BLOCK` where
            :func:`needs_blocks`, else ``None``.
        space: the design space the params were encoded in (see :func:`design_terms`).
        gain: the gain route (default ``base.control.gain``; see :func:`design_terms`).
            With ``"lmi"`` the evaluator takes ``(params, K)`` (K (B, n_max m, p) from
            :func:`lmi_gains`), else ``params``.
        full_order: the full-order stability check (default: on up to
            :data:`FULL_ORDER_MAX_ELEMENTS` elements; never on the surrogate route).
    """
    if block == -1:
        block = VMAP_BLOCK if needs_blocks() else None
    gain = _route(base, gain)
    fo = _full_order_default(base, full_order)
    start = reference_start(base)            # computed once, outside the traced batch
    if gain == "lmi":
        single = lambda pk: design_terms(pk[0], base, weights, space, gain=gain, K=pk[1],
                                         full_order=fo, modal_start=start)
    else:
        single = lambda prm: design_terms(prm, base, weights, space, gain=gain,
                                          full_order=fo, modal_start=start)
    if block is None:
        return jax.jit(jax.vmap(single))
    return jax.jit(lambda batch: jax.lax.map(single, batch, batch_size=block))


def _mesh():
    devices = np.asarray(jax.devices())                  # global: every process's devices
    return Mesh(devices, ("designs",)) if devices.size > 1 else None


def _chunk_size(n: int, chunk_size: int, mesh) -> int:
    size = min(chunk_size, n)
    if mesh is not None:
        size = -(-size // mesh.size) * mesh.size          # divisible by the device count
    return size


def _devices_in_parallel() -> bool:
    """Several devices or processes (which already run chunks in parallel)."""
    return jax.device_count() > 1 or jax.process_count() > 1


def default_threads() -> int:
    """Compiled calls :func:`evaluate_designs` runs at once by default: the CPU cores
    this process may use on a single-device, single-process CPU backend, else 1.

    One call of the compiled pipeline keeps about one core busy on XLA's CPU backend
    (its ops are small; ``user`` time ~ wall time), so two calls from two host threads
    on 2 cores ran 3 870 -> 6 490 designs/s on the phase-averaged surrogate route
    (issue 18). Several devices or processes already run in parallel: 1 there."""
    if jax.default_backend() != "cpu" or _devices_in_parallel():
        return 1
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return max(1, len(cores) if cores else (os.cpu_count() or 1))


def _threads(threads: int | None) -> int:
    if threads is None:
        return default_threads()
    try:
        t = operator.index(threads) if not isinstance(threads, bool) else None
    except TypeError:
        t = None
    if t is None or t < 1:
        raise ValueError(f"threads={threads!r}: must be an integer >= 1 (or None: "
                         f"default_threads())")
    if t > 1 and _devices_in_parallel():
        # chunks on several host threads would issue the sharding and gather
        # collectives in a different order on each process
        raise ValueError(f"threads={t}: host threads are for a one-device, single-process "
                         f"run; here {jax.device_count()} devices in "
                         f"{jax.process_count()} process(es) already run in parallel - "
                         "use threads=1 (or None)")
    return t


def _per_call(n: int, chunk_size: int, threads: int) -> int:
    """Designs per compiled call when ``threads`` calls share ``min(n, chunk_size)``."""
    return max(1, -(-min(n, chunk_size) // threads))


def _padded(params, start: int, size: int):
    """Rows ``start:start + size`` of params, padded with copies of the first design."""
    chunk = jax.tree_util.tree_map(lambda a: a[start:start + size], params)
    k = int(jax.tree_util.tree_leaves(chunk)[0].shape[0])
    if k < size:
        chunk = jax.tree_util.tree_map(
            lambda a: jnp.concatenate([a, jnp.repeat(a[:1], size - k, axis=0)]), chunk)
    return chunk, k


def _to_devices(chunk, mesh):
    """A host chunk as a (global) array sharded along the designs axis.

    With several processes each one passes only the rows its own devices hold
    (``make_array_from_process_local_data``), so no process needs the others' data.
    """
    if mesh is None:
        return chunk
    sharding = NamedSharding(mesh, PartitionSpec("designs"))
    if jax.process_count() == 1:
        return jax.device_put(chunk, sharding)

    def local(a):
        rows = [idx[0] for idx in sharding.addressable_devices_indices_map(a.shape).values()]
        lo, hi = min(r.start for r in rows), max(r.stop for r in rows)
        return jax.make_array_from_process_local_data(sharding, np.asarray(a[lo:hi]),
                                                      a.shape)

    return jax.tree_util.tree_map(local, chunk)


def _compiled(f, batch, size: int, mesh):
    """``f`` compiled ahead of time for chunks of ``size`` designs of ``batch``."""
    return f.lower(_to_devices(_padded(batch, 0, size)[0], mesh)).compile()


def _to_host(out: dict, k: int) -> dict:
    """(n,) NumPy arrays of a chunk's outputs, gathered from every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return {key: np.asarray(v)[:k] for key, v in out.items()}


def _progress_bar(chunks_done: int, chunks: int, designs_done: int, n: int, t0: float,
                  *, final: bool = False, line: ProgressLine | None = None) -> None:
    """One line on stderr (``line``: :class:`jbeam.progress.ProgressLine`), redrawn in
    place on a terminal and one line per update in a log, as the optimizer's bar."""
    width = 30
    fill = int(width * chunks_done / chunks)
    dt = time.perf_counter() - t0
    rate = designs_done / dt if dt > 0 else float("nan")
    eta = (n - designs_done) / rate if rate > 0 else float("nan")
    tail = f"{dt:.0f} s" if final else f"ETA {eta:.0f} s"
    line = line or ProgressLine()
    line.update(f"[{'#' * fill}{'.' * (width - fill)}] chunk {chunks_done}/{chunks}, "
                f"{designs_done}/{n} designs, {rate:.0f} designs/s, {tail}   ", final=final)


class _Progress:
    """Live progress of a host stage on stderr: a bar redrawn in place at most every
    ``every`` seconds, with designs/s and the ETA, and a final line."""

    def __init__(self, stage: str, n: int, show: bool, every: float = 1.0):
        self.stage, self.n, self.show, self.every = stage, n, show, every
        self.t0 = self.last = time.perf_counter()
        self.done = 0
        self.line = ProgressLine()

    def step(self, k: int = 1) -> None:
        self.done += k
        now = time.perf_counter()
        final = self.done >= self.n
        if not self.show or (not final and now - self.last < self.every):
            return
        self.last = now
        width = 30
        fill = int(width * self.done / self.n)
        dt = now - self.t0
        rate = self.done / dt if dt > 0 else float("nan")
        eta = (self.n - self.done) / rate if rate > 0 else float("nan")
        tail = f"{dt:.0f} s" if final else f"ETA {eta:.0f} s"
        self.line.update(f"{self.stage}: [{'#' * fill}{'.' * (width - fill)}] "
                         f"{self.done}/{self.n} designs, {rate:.2f} designs/s, {tail}   ",
                         final=final)


def evaluate_designs(params: DesignParams, base: Config, weights: LossWeights, *,
                     chunk_size: int = 1024, evaluator=None, shard: bool = True,
                     space: DesignSpace | None = None, progress: bool = False,
                     gain: str | None = None, K=None, full_order: bool | None = None,
                     executor=None, threads: int | None = None) -> dict:
    """Evaluate a batch of designs; returns a dict of (n,) NumPy arrays (loss terms).

    Args:
        params: batched :class:`DesignParams` (leading axis = designs). Under
            ``jax.distributed`` every process passes the same global batch (e.g. from
            :func:`random_designs` with one seed) and feeds only its own rows.
        base, weights: the fixed design and the loss weights.
        chunk_size: designs per compiled call (the last chunk is padded, so one
            compilation serves all chunks); without ``evaluator`` at most ``n``.
        evaluator: a :func:`batch_evaluator` to reuse (avoids recompiling; it must have
            been built with the same ``space``); every chunk then has exactly
            ``chunk_size`` designs (rounded up to the device count), so an AOT-compiled
            one (``.lower(batch).compile()``) serves any ``n``.
        shard: shard each chunk over all devices when there are several.
        space: the design space the params were encoded in (see :func:`design_terms`).
        progress: a live bar on stderr (chunks done, designs/s, ETA; process 0 only).
        gain: the gain route (default ``base.control.gain``, see :func:`design_terms`);
            an ``evaluator`` must have been built for the same route (with an
            ``evaluator`` and no ``gain``, it gets ``params``, or ``(params, K)`` if K
            is given).
        K: (n, n_max m, p) LMI gains for ``gain="lmi"`` (default: :func:`lmi_gains`,
            through ``executor``).
        full_order: see :func:`batch_evaluator`.
        threads: compiled calls in flight at once, each on its own host thread (default
            :func:`default_threads`: the cores on a one-device CPU backend, else 1).
            Without ``evaluator`` the batch is split so that every thread has a chunk
            (``ceil(min(n, chunk_size) / threads)`` designs per call, compiled once
            before the threads start). For a given chunk size the results do not
            depend on it (bit for bit); a different chunk size can change them at
            round-off.
            More than 1 is refused with several devices or processes.

    Returns:
        The terms of :func:`design_terms` per design, on every process.
    """
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: must be >= 1")
    if evaluator is None or gain is not None:
        gain = _route(base, gain)
    elif K is not None:
        gain = "lmi"                  # a given evaluator of unknown route: as called
    f = evaluator or batch_evaluator(base, weights, space=space, gain=gain,
                                     full_order=full_order)
    if gain == "lmi":
        if K is None:
            K = lmi_gains(params, base, space, executor=executor, progress=progress)[0]
        params = (params, jnp.asarray(K))
    mesh = _mesh() if shard else None
    if mesh is None and jax.process_count() > 1:
        raise ValueError("shard=False under jax.distributed: every process would need "
                         "the whole batch on its own devices")
    threads = _threads(threads)
    size = _chunk_size(n if evaluator is None else chunk_size, chunk_size, mesh)
    if evaluator is None and threads > 1:
        size = _chunk_size(n, _per_call(n, chunk_size, threads), mesh)
        # compiled once here: the threads' first calls would each trace and compile
        f = _compiled(f, params, size, mesh)
    chunks = -(-n // size)
    show = progress and jax.process_index() == 0
    outputs, done, t0, line = [], 0, time.perf_counter(), ProgressLine()

    def run(start):
        chunk, k = _padded(params, start, size)
        return _to_host(f(_to_devices(chunk, mesh)), k), k        # blocks: host arrays

    starts = range(0, n, size)
    pool = (concurrent.futures.ThreadPoolExecutor(min(threads, chunks))
            if threads > 1 and chunks > 1 else None)     # a pool costs ~0.7 ms to start
    try:
        for c, (out, k) in enumerate(pool.map(run, starts) if pool else map(run, starts)):
            outputs.append(out)                          # in order, as chunks finish
            done += k
            if show:
                _progress_bar(c + 1, chunks, done, n, t0, final=c + 1 == chunks,
                              line=line)
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    return {key: np.concatenate([o[key] for o in outputs]) for key in outputs[0]}


def feasibility_flags(terms: dict, centres: dict, base: Config) -> list[list[str]]:
    """What keeps each design from being built, from the sweep's own numbers (host).

    Args:
        terms: (n,) arrays of :func:`design_terms` (``loss``, ``rho``, ``peak_u`` [V]).
        centres: :func:`centres_of` of the same designs (``actuator_centres`` (n, m),
            ``sensor_centres`` (n, p) [m]).
        base: gives the patch length l_p [m] and ``voltage_limit`` [V].

    Returns:
        Per design a list of flags (empty = feasible):

        * ``"overlap"``: two patches (an actuator with a sensor, or two of one kind)
          closer than ``l_p`` centre to centre;
        * ``"voltage"``: ``peak_u``, the loss's own peak held voltage (the first
          ``voltage_periods`` periods of the reduced loop's response to the tap, at the
          loss's arrival times), over ``voltage_limit``. It is a lower bound of the
          whole-response, full-order peak, so an unflagged design can still fail
          :func:`jbeam.design.certify.certify`;
        * ``"unstable"``: ``rho`` (the loss's smooth upper bound of the spectral radius
          of the reduced loop) >= 1, or not finite;
        * ``"unstable-full"``: ``rho_full`` (the same bound for the loop closed around
          the full-order FE model, where :func:`design_terms` checked it; NaN = not
          checked) >= 1 or infinite;
        * ``"non-finite"``: the loss, ``rho`` or ``peak_u`` is not finite (the pipeline
          failed for this design: nothing it reports about it can be trusted; also
          where the LMI design step failed on the ``"lmi"`` route).
    """
    act = np.atleast_2d(np.asarray(centres["actuator_centres"], dtype=float))
    sen = np.atleast_2d(np.asarray(centres["sensor_centres"], dtype=float))
    allc = np.concatenate([act, sen], axis=1)
    lp = float(base.patches.length)
    d = np.abs(allc[:, :, None] - allc[:, None, :])
    iu = np.triu_indices(allc.shape[1], 1)
    overlap = np.any(d[:, iu[0], iu[1]] < lp, axis=1)
    peak = np.asarray(terms["peak_u"], dtype=float)
    rho = np.asarray(terms["rho"], dtype=float)
    voltage = ~(peak <= float(base.voltage_limit))            # NaN counts as over
    unstable = ~(rho < 1.0)
    bad = ~(np.isfinite(np.asarray(terms["loss"], dtype=float)) & np.isfinite(rho)
            & np.isfinite(peak))
    rho_full = np.asarray(terms.get("rho_full", np.full(rho.shape, np.nan)), dtype=float)
    unstable_full = rho_full >= 1.0                          # NaN (not checked): False
    names = (("overlap", overlap), ("voltage", voltage), ("unstable", unstable),
             ("unstable-full", unstable_full), ("non-finite", bad))
    return [[name for name, mask in names if mask[i]] for i in range(allc.shape[0])]


def _overlapping(act, sen, lp: float) -> list[str]:
    """The overlapping pairs of one design, e.g. ``"actuator 1 / sensor 2"`` (1-based)."""
    named = ([(f"actuator {j + 1}", c) for j, c in enumerate(act)]
             + [(f"sensor {j + 1}", c) for j, c in enumerate(sen)])
    return [f"{a} / {b}" for i, (a, ca) in enumerate(named) for b, cb in named[i + 1:]
            if abs(ca - cb) < lp]


def _lmi_one(config: Config, n_max: int) -> tuple[np.ndarray | None, str | None]:
    """The POF LMI gain of one fixed point, padded to ``n_max`` blocks (a worker's job):
    :func:`jbeam.design.certify.lmi_design`, as :func:`jbeam.design.certify.certify`
    makes it. Returns ``(K, None)`` or ``(None, why)``."""
    jax.config.update("jax_enable_x64", True)

    try:
        ss, _ = design_models(config, full_order=False)
        design = lmi_design(config, ss)
    except (JBeamError, np.linalg.LinAlgError) as exc:
        return None, f"design failed: {type(exc).__name__}: {exc}"
    return np.asarray(pad_gain(design.K, int(config.control.N), n_max,
                               ss.B.shape[1])), None


def lmi_gains(params: DesignParams, base: Config, space: DesignSpace | None = None, *,
              executor=None, progress: bool = False) -> tuple[np.ndarray, list]:
    """The POF LMI gain of every design of a batch (host; ``[control] gain = "lmi"``).

    Each design's fixed point (:func:`_host_config`: centres, tau, poles) goes through
    :func:`jbeam.design.certify.lmi_design`, as in certification; the LMI is a small
    conic program per design (~0.2 s on this CPU), so a sweep on this route is bounded
    by it. ``executor``: any ``concurrent.futures.Executor`` (default: this process,
    one design after another - a process pool pays a JAX start per worker).

    Returns:
        (K (n, n_max m, p) [V/V], NaN where the design step failed; per design None or
        the reason it failed).
    """
    space = space or default_space(base)
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    m, p = base.patches.n_actuators, base.patches.n_sensors
    configs = [_host_config(params, i, base, space) for i in range(n)]
    bar = _Progress("LMI gains", n, progress and jax.process_index() == 0)
    if executor is None:
        results = []
        for c in configs:
            results.append(_lmi_one(c, space.n_max))
            bar.step()
    else:
        futures = [executor.submit(_lmi_one, c, space.n_max) for c in configs]
        for _ in concurrent.futures.as_completed(futures):
            bar.step()
        results = [f.result() for f in futures]
    K = np.full((n, space.n_max * m, p), np.nan)
    for i, (k, _) in enumerate(results):
        if k is not None:
            K[i] = k
    return K, [why for _, why in results]


def _certify_one(config: Config, target_damping=None, *, weights=None,
                 refine_steps: int | None = None, problem=None) -> dict:
    """One fixed point through :meth:`DesignProblem.certify` (runs in a worker process).

    ``target_damping`` (optional) replaces ``config.control.target_damping``. Returns a
    plain dict: ``ok`` (the LMI design step succeeded), the :meth:`PofDesign.summary`
    keys of the LMI design (``norm_K``, ``rho_K``, ...; when ok), then the
    :meth:`CertifiedDesign.summary` keys (``certified``, ``reasons``, ``loss``, the
    voltage, cost-certificate and full-order numbers), or ``error``.
    """
    jax.config.update("jax_enable_x64", True)

    if target_damping is not None:
        config = dataclasses.replace(config, control=dataclasses.replace(
            config.control, target_damping=np.asarray(target_damping, dtype=float)))
    try:
        # through the sweep's DesignProblem where given (its weights and padded width:
        # the scale the sweep ranked on); each design's own designed modes at its tau
        # (alone: the problem of designing this configuration as it is)
        problem = problem or DesignProblem.for_config(config, weights=weights)
        res = problem.certify(config, refine_steps=refine_steps, designed=None)
    except JBeamError as exc:              # e.g. mode separation: nothing to certify
        reason = f"{type(exc).__name__}: {exc}"
        return {"ok": False, "certified": False, "reasons": [reason], "error": reason}
    out = {"ok": res.design is not None}
    if res.design is not None:
        out.update(res.design.summary())
    else:
        out["error"] = res.error
    out.update(res.summary(glossary=False))       # the sweep's JSON carries it once
    return out


def _host_config(params: DesignParams, i: int, base: Config,
                 space: DesignSpace | None) -> Config:
    """Design ``i`` of batched params as a concrete (NumPy, float tau) configuration."""
    one = jax.tree_util.tree_map(lambda a: np.asarray(a[i]), params)
    cfg = config_from_params(one, base, space)
    cfg = jax.tree_util.tree_map(lambda a: np.asarray(a) if hasattr(a, "shape") else a, cfg)
    return dataclasses.replace(cfg, control=dataclasses.replace(
        cfg.control, tau=float(np.asarray(cfg.control.tau))))


def certify_designs(params: DesignParams, base: Config, *, weights: LossWeights | None = None,
                    space: DesignSpace | None = None, refine_steps: int | None = None,
                    executor=None, max_workers: int = 2,
                    progress: bool = False) -> list[dict]:
    """Certify each of a batch of designs (host side, in parallel) through the sweep's
    :class:`~jbeam.design.problem.DesignProblem` (``base``, ``weights``, ``space``).

    Args:
        params: batched :class:`DesignParams`.
        base: the fixed design.
        weights: loss weights (default :func:`~jbeam.design.objective.calibrated_weights` of
            ``base``: every design is scored on the sweep's scale).
        space: the design space the params were encoded in (default that of ``base``).
        refine_steps: LQ-optimal refinement steps (default ``[control].refine_steps``).
        executor: any ``concurrent.futures.Executor``; default a spawn-based
            ``ProcessPoolExecutor(max_workers)`` (fork is unsafe after JAX starts). On a
            cluster pass e.g. ``dask.distributed.Client(...).get_executor()`` (the
            ``distributed`` extra); configs, weights and results are plain picklable
            objects.
        progress: a live bar on stderr as the certifications complete (designs/s, ETA).

    Returns:
        One dict per design (see :func:`_certify_one`): ``certified`` and ``reasons``
        (the failed checks), ``ok`` (the design step ran), the numbers.
    """

    if weights is None:
        weights = calibrated_weights(base)
    space = space or default_space(base)
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    configs = [_host_config(params, i, base, space) for i in range(n)]
    problem = DesignProblem(base=base, weights=weights, space=space)
    own = executor is None
    if own:
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [executor.submit(_certify_one, c, problem=problem,
                                   refine_steps=refine_steps) for c in configs]
        bar = _Progress("certification", n, progress and jax.process_index() == 0)
        for _ in concurrent.futures.as_completed(futures):
            bar.step()
        return [f.result() for f in futures]
    finally:
        if own:
            executor.shutdown()


def centres_of(params: DesignParams, base: Config, space: DesignSpace | None = None) -> dict:
    """Physical design variables of (batched) params: centres [m], damping targets, tau [s].

    The damping targets need each layout's open-loop damping (its own FE model), so a
    batch runs one design at a time (same shapes every call: JAX's op caches serve
    them all); for the centres of a large batch alone use
    :func:`jbeam.design.objective.decode`.
    """
    space = space or default_space(base)

    def physical(p):
        cfg = config_from_params(p, base, space)
        return {"actuator_centres": cfg.patches.actuator_centres,
                "sensor_centres": cfg.patches.sensor_centres,
                "target_damping": cfg.control.target_damping, "tau": cfg.control.tau}

    if not np.ndim(params.log_tau):
        return {k: np.asarray(v) for k, v in physical(params).items()}
    rows = [physical(jax.tree_util.tree_map(lambda a: a[i], params))
            for i in range(int(np.shape(params.log_tau)[0]))]
    return {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}


def _announced_compile(base, weights, space, gain, full_order, batch, size, mesh,
                       threads: int, show: bool):
    """The sweep's pipeline compiled ahead of time, announced on stderr: ``(evaluator,
    seconds)``. On a terminal the time completes the line; in a pipe or a log the line
    ends first, so a reader that waits for whole lines does not see a silent minute."""
    tty = is_terminal(sys.stderr)
    if show:
        at_once = f", {threads} at a time" if threads > 1 else ""
        print(f"compiling the pipeline ({gain} gain) for chunks of {size} designs"
              f"{at_once} (one call; about a minute on 2 cores the first time) ...",
              end="" if tty else "\n", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    evaluator = _compiled(batch_evaluator(base, weights, space=space, gain=gain,
                                          full_order=full_order), batch, size, mesh)
    compile_s = time.perf_counter() - t0
    if show:
        print(f" {compile_s:.1f} s" if tty else f"compiled in {compile_s:.1f} s",
              file=sys.stderr, flush=True)
    return evaluator, compile_s


def _top_rows(order, params, base, space, out, cost, feasible, flags, gain, why) -> list:
    """The sweep's table rows of the designs ``order`` (ranked), JSON-ready."""
    phys = centres_of(jax.tree_util.tree_map(lambda a: a[order], params), base, space)
    lp = float(base.patches.length)
    num = lambda v: float(v) if np.isfinite(v) else None
    return [{"rank": k + 1, "index": int(i), "feasible": bool(feasible[i]),
             "flags": flags[i], "gain": gain, "cost": float(cost[i]),
             "loss": float(out["loss"][i]), "quadratic": float(out["quadratic"][i]),
             "rho": float(out["rho"][i]), "rho_full": num(out["rho_full"][i]),
             "peak_u_V": float(out["peak_u"][i]),
             "tip": float(out["tip"][i]), "tau_s": float(out["tau"][i]),
             "actuator_centres_m": phys["actuator_centres"][k].tolist(),
             "sensor_centres_m": phys["sensor_centres"][k].tolist(),
             "target_damping": phys["target_damping"][k].tolist(),
             "overlapping": _overlapping(phys["actuator_centres"][k],
                                         phys["sensor_centres"][k], lp),
             **({"K": np.asarray(out["K"][i]).tolist()} if "K" in out else {}),
             **({"error": why[i]} if why[i] is not None else {})}
            for k, i in enumerate(order)]


def run_sweep(base: Config, n_designs: int, seed: int = 0, *, weights=None,
              chunk_size: int = 1024, top: int = 5, space: DesignSpace | None = None,
              progress: bool = True, evaluator=None, gain: str | None = None,
              full_order: bool | None = None, certify_top: int = 0,
              executor=None, threads: int | None = None) -> dict:
    """Random buildable designs around ``base`` (:func:`random_designs`: layouts drawn
    without overlap, so ``n_feasible`` counts designs that fail on physics) through the
    whole pipeline, timed, ranked.

    Every design is evaluated with the gain route ``gain`` (default the configuration's
    ``[control] gain``: ``"optimal"`` - K optimized on the cost, batched over the
    designs; ``"lmi"`` - the POF LMI per design, then the batched cost) on the
    configured tap (``[disturbance]``; ``timing = "any"``: the phase-averaged cost), and
    ranked feasible first (:func:`feasibility_flags`: no patch overlap, worst-phase
    peak voltage within the limit, stable on the design model and, where checked, on
    the full-order model), then by ``cost`` (:func:`design_terms`: the value
    certification reports). Every row carries ``feasible`` and ``flags``.

    Args:
        progress: live progress on stderr (compilation, LMI gains, chunks,
            certification: designs/s, ETA).
        evaluator: a compiled evaluator for chunks of ``chunk_size`` designs on the same
            route (reuse; skips the compilation, ``compile_s`` is then 0).
        full_order: see :func:`batch_evaluator`.
        certify_top: certify the best ``certify_top`` rows with
            :func:`jbeam.design.certify.certify` (:func:`certify_designs`, through
            ``executor``; default a 2-process pool): the rows gain ``certified``,
            ``certified_cost`` and ``certify_reasons``.
        threads: compiled calls in flight at once (:func:`evaluate_designs`); without
            ``evaluator`` the pipeline is compiled for
            ``ceil(min(n_designs, chunk_size) / threads)`` designs per call.

    Returns ``{"n_designs", "n_feasible", "drawn", "tau_s", "gain", "compile_s",
    "designs_per_s", "stage_s", "best", "top", "n_devices", "n_processes", "r0",
    "voltage_limit_V", "timing", "n_threads"}`` (``drawn``: :func:`how_drawn`);
    ``designs_per_s`` is measured after compilation over the whole pipeline per design
    (the LMIs included on that route). Under ``jax.distributed`` every process runs
    this with the same arguments; the designs are split over all processes' devices
    (the LMIs are not: every process solves them all) and every process returns the same
    (gathered) result.
    """

    weights = calibrated_weights(base, weights)
    space = space or default_space(base)
    gain = _route(base, gain)
    params = random_designs(base, n_designs, seed, space=space)
    mesh = _mesh()
    if gain == "optimal" and evaluator is None:
        chunk_size = min(chunk_size, OPTIMAL_CHUNK)        # the bar moves every chunk
    threads = _threads(threads)
    if evaluator is None:
        chunk_size = _per_call(n_designs, chunk_size, threads)
    size = _chunk_size(n_designs, chunk_size, mesh)
    show = progress and jax.process_index() == 0
    stage_s = {}
    K, why = None, [None] * n_designs
    if gain == "lmi":
        t0 = time.perf_counter()
        K, why = lmi_gains(params, base, space, executor=executor, progress=show)
        stage_s["lmi"] = time.perf_counter() - t0
    batch = params if K is None else (params, jnp.asarray(K))
    compile_s = 0.0
    if evaluator is None:
        evaluator, compile_s = _announced_compile(base, weights, space, gain, full_order,
                                                  batch, size, mesh, threads, show)
    t0 = time.perf_counter()
    out = evaluate_designs(params, base, weights, chunk_size=size, evaluator=evaluator,
                           space=space, progress=show, gain=gain, K=K, threads=threads)
    stage_s["evaluation"] = time.perf_counter() - t0
    seconds = sum(stage_s.values())
    cost = np.where(np.isfinite(out["cost"]), out["cost"], np.inf)
    patches = decode(params, base, space)[0]                 # every design's centres
    centres = {"actuator_centres": np.asarray(patches.actuator_centres),
               "sensor_centres": np.asarray(patches.sensor_centres)}
    flags = feasibility_flags(out, centres, base)
    feasible = np.asarray([not f for f in flags])
    order = np.lexsort((cost, ~feasible))[:top]            # feasible first, then by cost
    rows = _top_rows(order, params, base, space, out, cost, feasible, flags, gain, why)
    if certify_top > 0:
        sel = order[:certify_top]
        t0 = time.perf_counter()
        certs = certify_designs(jax.tree_util.tree_map(lambda a: a[sel], params), base,
                                weights=weights, space=space, executor=executor,
                                progress=show)
        stage_s["certification"] = time.perf_counter() - t0
        for row, c in zip(rows, certs):
            row.update({"certified": bool(c["certified"]),
                        "certified_cost": c.get("loss"),
                        "certify_reasons": list(c["reasons"])})
    return {"n_designs": int(n_designs), "n_feasible": int(feasible.sum()),
            "drawn": how_drawn(base), "tau_s": float(base.control.tau), "gain": gain,
            "compile_s": compile_s,
            "designs_per_s": n_designs / seconds, "stage_s": stage_s, "best": rows[0],
            "top": rows, "n_devices": jax.device_count(), "n_threads": threads,
            "n_processes": jax.process_count(), "r0": float(weights.r0),
            "voltage_limit_V": float(base.voltage_limit), "timing": weights.timing}
