"""Batched design sweeps: jit/vmap, chunking, sharding over devices, LMIs in an executor.

* :func:`evaluate_designs` runs the whole differentiable pipeline (FE -> modes -> state
  space -> discretise -> G -> K surrogate -> closed-loop loss) over a batch of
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
  The cure is structural: keep every batched LAPACK call small. On an affected CPU
  backend the batch runs as ``lax.map`` of vmapped blocks of :data:`VMAP_BLOCK`
  designs (never hung, and as fast: the work per design is the same); elsewhere
  (GPU/TPU, newer jaxlib) as one whole-batch vmap. :func:`needs_blocks` decides.
* :func:`random_designs` encodes its designs with :func:`jbeam.design.objective.encode`, the
  inverse of the :func:`jbeam.design.objective.decode` the loss uses, in the same
  :class:`~jbeam.design.objective.DesignSpace` (one encoder/decoder pair: every design runs at
  the configured tau).
* :func:`feasibility_flags` marks what cannot be built - overlapping patches, a peak
  voltage over the limit, an unstable loop - and :func:`run_sweep` ranks the feasible
  designs first.
* :func:`certify_designs` runs :func:`jbeam.design.certify.certify` (LMI design, cost
  certificate, voltage and full-order checks) on many fixed points through any
  ``concurrent.futures.Executor`` (a spawn-based process pool by default; pass a
  dask.distributed or Ray executor on a cluster).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jbeam.config import Config
from jbeam.design.objective import (
    DesignParams,
    DesignSpace,
    LossWeights,
    config_from_params,
    decode,
    default_space,
    encode,
)

__all__ = ["random_designs", "evaluate_designs", "certify_designs", "batch_evaluator",
           "run_sweep", "centres_of", "design_terms", "feasibility_flags", "needs_blocks",
           "VMAP_BLOCK", "initialize_distributed"]


def design_terms(params: DesignParams, base: Config, weights: LossWeights,
                 space: DesignSpace | None = None) -> dict:
    """The loss terms of one design: the one place the sweep calls the objective.

    ``space`` must be the one the params were encoded in (default
    :func:`~jbeam.design.objective.default_space` of ``base``, as in :func:`random_designs`).
    """
    from jbeam.control.pof_design import objective

    return objective.design_loss(params, base, weights, space=space)[1]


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


def random_designs(base: Config, n: int, seed: int = 0, *, damping_range=(0.02, 0.3),
                   space: DesignSpace | None = None) -> DesignParams:
    """``n`` random designs around ``base``, at ``base``'s tau (deterministic in ``seed``).

    Centres are uniform over the middle 96 % of their range ``[l_p/2, L - l_p/2]`` [m];
    each mode's damping is ``zeta_open + (1 - zeta_open) u`` with ``u`` uniform in
    ``damping_range`` (the fraction :func:`jbeam.design.objective.decode` returns; only the
    designed modes use it); tau is ``base.control.tau`` [s]. Encoded with
    :func:`jbeam.design.objective.encode` in ``space`` (default
    :func:`~jbeam.design.objective.default_space` of ``base``): pass the same ``space`` to
    :func:`batch_evaluator` / :func:`evaluate_designs`.

    Returns:
        Batched :class:`DesignParams` (leading axis n).
    """
    if n < 1:
        raise ValueError(f"n_designs={n}: must be >= 1")
    lo_u, hi_u = damping_range
    if not 0 < lo_u <= hi_u < 1:
        raise ValueError(f"damping_range={damping_range!r}: need 0 < lo <= hi < 1 "
                         "(fractions of the way from the open-loop damping to 1)")
    space = space or default_space(base)
    tau = float(base.control.tau)
    if not float(space.tau_min) <= tau <= float(space.tau_max):
        raise ValueError(f"tau={tau} s lies outside the design space's "
                         f"[{float(space.tau_min)}, {float(space.tau_max)}] s")
    rng = np.random.default_rng(seed)
    m, p = base.patches.n_actuators, base.patches.n_sensors
    lp = float(base.patches.length)
    lo, hi = lp / 2, float(base.beam.length) - lp / 2
    frac = rng.uniform(lo_u, hi_u, size=(n, base.n_modes))     # draw order kept: frac,
    act = lo + (hi - lo) * rng.uniform(0.02, 0.98, (n, m))       # actuators, sensors
    sen = lo + (hi - lo) * rng.uniform(0.02, 0.98, (n, p))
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
                    space: DesignSpace | None = None):
    """Jitted batch evaluation returning the loss terms per design (one compilation).

    Args:
        block: designs per vmapped block inside ``jax.lax.map(..., batch_size=block)``;
            ``None`` vmaps the whole batch; the default picks :data:`VMAP_BLOCK` where
            :func:`needs_blocks`, else ``None``.
        space: the design space the params were encoded in (see :func:`design_terms`).
    """
    if block == -1:
        block = VMAP_BLOCK if needs_blocks() else None
    single = lambda prm: design_terms(prm, base, weights, space)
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


def _to_host(out: dict, k: int) -> dict:
    """(n,) NumPy arrays of a chunk's outputs, gathered from every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return {key: np.asarray(v)[:k] for key, v in out.items()}


def _progress_bar(chunks_done: int, chunks: int, designs_done: int, n: int, t0: float,
                  *, final: bool = False) -> None:
    """One line on stderr, redrawn in place (as the optimizer's bar)."""
    width = 30
    fill = int(width * chunks_done / chunks)
    dt = time.perf_counter() - t0
    rate = designs_done / dt if dt > 0 else float("nan")
    eta = (n - designs_done) / rate if rate > 0 else float("nan")
    tail = f"{dt:.0f} s" if final else f"ETA {eta:.0f} s"
    print(f"\r[{'#' * fill}{'.' * (width - fill)}] chunk {chunks_done}/{chunks}, "
          f"{designs_done}/{n} designs, {rate:.0f} designs/s, {tail}   ",
          end="\n" if final else "", file=sys.stderr, flush=True)


def evaluate_designs(params: DesignParams, base: Config, weights: LossWeights, *,
                     chunk_size: int = 1024, evaluator=None, shard: bool = True,
                     space: DesignSpace | None = None, progress: bool = False) -> dict:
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

    Returns:
        The terms of :func:`design_terms` per design, on every process.
    """
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: must be >= 1")
    f = evaluator or batch_evaluator(base, weights, space=space)
    mesh = _mesh() if shard else None
    if mesh is None and jax.process_count() > 1:
        raise ValueError("shard=False under jax.distributed: every process would need "
                         "the whole batch on its own devices")
    size = _chunk_size(n if evaluator is None else chunk_size, chunk_size, mesh)
    chunks = -(-n // size)
    show = progress and jax.process_index() == 0
    outputs, done, t0 = [], 0, time.perf_counter()
    for c, start in enumerate(range(0, n, size)):
        chunk, k = _padded(params, start, size)
        outputs.append(_to_host(f(_to_devices(chunk, mesh)), k))   # blocks: host arrays
        done += k
        if show:
            _progress_bar(c + 1, chunks, done, n, t0, final=c + 1 == chunks)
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
        * ``"non-finite"``: the loss, ``rho`` or ``peak_u`` is not finite (the pipeline
          failed for this design: nothing it reports about it can be trusted).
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
    names = (("overlap", overlap), ("voltage", voltage), ("unstable", unstable),
             ("non-finite", bad))
    return [[name for name, mask in names if mask[i]] for i in range(allc.shape[0])]


def _overlapping(act, sen, lp: float) -> list[str]:
    """The overlapping pairs of one design, e.g. ``"actuator 1 / sensor 2"`` (1-based)."""
    named = ([(f"actuator {j + 1}", c) for j, c in enumerate(act)]
             + [(f"sensor {j + 1}", c) for j, c in enumerate(sen)])
    return [f"{a} / {b}" for i, (a, ca) in enumerate(named) for b, cb in named[i + 1:]
            if abs(ca - cb) < lp]


def _certify_one(config: Config, target_damping=None, *, weights=None,
                 refine_steps: int | None = None) -> dict:
    """One fixed point through :func:`jbeam.design.certify.certify` (runs in a worker process).

    ``target_damping`` (optional) replaces ``config.control.target_damping``. Returns a
    plain dict: ``ok`` (the LMI design step succeeded), the :meth:`PofDesign.summary`
    keys of the LMI design (``norm_K``, ``rho_K``, ...; when ok), then the
    :meth:`CertifiedDesign.summary` keys (``certified``, ``reasons``, ``loss``, the
    voltage, cost-certificate and full-order numbers), or ``error``.
    """
    jax.config.update("jax_enable_x64", True)
    from jbeam.design.certify import certify
    from jbeam.errors import JBeamError

    if target_damping is not None:
        config = dataclasses.replace(config, control=dataclasses.replace(
            config.control, target_damping=np.asarray(target_damping, dtype=float)))
    try:
        res = certify(config, weights, refine_steps=refine_steps)
    except JBeamError as exc:              # e.g. mode separation: nothing to certify
        reason = f"{type(exc).__name__}: {exc}"
        return {"ok": False, "certified": False, "reasons": [reason], "error": reason}
    out = {"ok": res.design is not None}
    if res.design is not None:
        out.update(res.design.summary())
    else:
        out["error"] = res.error
    out.update(res.summary())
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
                    executor=None, max_workers: int = 2) -> list[dict]:
    """:func:`jbeam.design.certify.certify` of each of a batch of designs (host side, in parallel).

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

    Returns:
        One dict per design (see :func:`_certify_one`): ``certified`` and ``reasons``
        (the failed checks), ``ok`` (the design step ran), the numbers.
    """
    from jbeam.design.objective import calibrated_weights

    if weights is None:
        weights = calibrated_weights(base)
    space = space or default_space(base)
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    configs = [_host_config(params, i, base, space) for i in range(n)]
    own = executor is None
    if own:
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [executor.submit(_certify_one, c, weights=weights,
                                   refine_steps=refine_steps) for c in configs]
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


def run_sweep(base: Config, n_designs: int, seed: int = 0, *, weights=None,
              chunk_size: int = 1024, top: int = 5, space: DesignSpace | None = None,
              progress: bool = True, evaluator=None) -> dict:
    """Random designs around ``base`` through the whole pipeline, timed, ranked.

    Designs are ranked feasible first (:func:`feasibility_flags`: no patch overlap,
    peak voltage within the limit, stable), then by loss. Every row carries
    ``feasible`` and ``flags``.

    Args:
        progress: a live bar on stderr (compilation, then chunks, designs/s, ETA).
        evaluator: a compiled evaluator for chunks of ``chunk_size`` designs (reuse;
            skips the compilation, ``compile_s`` is then 0).

    Returns ``{"n_designs", "n_feasible", "tau_s", "compile_s", "designs_per_s", "best",
    "top", "n_devices", "n_processes", "r0", "voltage_limit_V"}``; ``designs_per_s`` is
    measured after compilation over the whole pipeline per design. Under
    ``jax.distributed`` every process runs this with the same arguments; the designs
    are split over all processes' devices and every process returns the same
    (gathered) result.
    """
    from jbeam.design.objective import calibrated_weights

    weights = calibrated_weights(base, weights)
    space = space or default_space(base)
    params = random_designs(base, n_designs, seed, space=space)
    mesh = _mesh()
    size = _chunk_size(n_designs, chunk_size, mesh)
    show = progress and jax.process_index() == 0
    compile_s = 0.0
    if evaluator is None:
        if show:
            print(f"compiling the pipeline for chunks of {size} designs ...", end="",
                  file=sys.stderr, flush=True)
        first = _to_devices(_padded(params, 0, size)[0], mesh)
        t0 = time.perf_counter()
        evaluator = batch_evaluator(base, weights, space=space).lower(first).compile()
        compile_s = time.perf_counter() - t0
        if show:
            print(f" {compile_s:.1f} s", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    out = evaluate_designs(params, base, weights, chunk_size=size, evaluator=evaluator,
                           space=space, progress=show)
    seconds = time.perf_counter() - t0
    loss = np.where(np.isfinite(out["loss"]), out["loss"], np.inf)
    patches = decode(params, base, space)[0]                 # every design's centres
    centres = {"actuator_centres": np.asarray(patches.actuator_centres),
               "sensor_centres": np.asarray(patches.sensor_centres)}
    flags = feasibility_flags(out, centres, base)
    feasible = np.asarray([not f for f in flags])
    order = np.lexsort((loss, ~feasible))[:top]            # feasible first, then by loss
    phys = centres_of(jax.tree_util.tree_map(lambda a: a[order], params), base, space)
    lp = float(base.patches.length)
    rows = [{"rank": k + 1, "index": int(i), "feasible": bool(feasible[i]),
             "flags": flags[i], "loss": float(loss[i]),
             "rho": float(out["rho"][i]), "peak_u_V": float(out["peak_u"][i]),
             "tip": float(out["tip"][i]), "tau_s": float(out["tau"][i]),
             "actuator_centres_m": phys["actuator_centres"][k].tolist(),
             "sensor_centres_m": phys["sensor_centres"][k].tolist(),
             "target_damping": phys["target_damping"][k].tolist(),
             "overlapping": _overlapping(phys["actuator_centres"][k],
                                         phys["sensor_centres"][k], lp)}
            for k, i in enumerate(order)]
    return {"n_designs": int(n_designs), "n_feasible": int(feasible.sum()),
            "tau_s": float(base.control.tau), "compile_s": compile_s,
            "designs_per_s": n_designs / seconds, "best": rows[0], "top": rows,
            "n_devices": jax.device_count(), "n_processes": jax.process_count(),
            "r0": float(weights.r0), "voltage_limit_V": float(base.voltage_limit)}
