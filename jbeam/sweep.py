"""Batched design sweeps: jit/vmap, chunking, sharding over devices, LMIs in an executor.

* :func:`evaluate_designs` runs the whole differentiable pipeline (FE -> modes -> state
  space -> discretise -> G -> K surrogate -> closed-loop loss) over a batch of
  :class:`~jbeam.objective.DesignParams` with ``jax.jit(jax.vmap(...))``, in chunks of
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
* :func:`certify_designs` runs the host-side LMI design of many fixed points through any
  ``concurrent.futures.Executor`` (a spawn-based process pool by default; pass a
  dask.distributed or Ray executor on a cluster).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jbeam.config import Config
from jbeam.objective import DesignParams, LossWeights, config_from_params

__all__ = ["random_designs", "evaluate_designs", "certify_designs", "batch_evaluator",
           "run_sweep", "centres_of", "design_terms", "needs_blocks", "VMAP_BLOCK",
           "initialize_distributed"]


def design_terms(params: DesignParams, base: Config, weights: LossWeights) -> dict:
    """The loss terms of one design: the one place the sweep calls the objective."""
    from jbeam import objective

    return objective.design_loss(params, base, weights)[1]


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


def random_designs(base: Config, n: int, seed: int = 0, *, damping_range=(0.02, 0.3)
                   ) -> DesignParams:
    """``n`` random designs around ``base``: centres uniform over their bounds, damping
    targets uniform in ``damping_range``, tau of ``base`` (deterministic in ``seed``)."""
    if n < 1:
        raise ValueError(f"n_designs={n}: must be >= 1")
    rng = np.random.default_rng(seed)
    logit = lambda p: np.log(p) - np.log1p(-p)
    m, p = base.patches.n_actuators, base.patches.n_sensors
    r = base.n_modes
    zeta = rng.uniform(*damping_range, size=(n, r))
    return DesignParams(actuator=jnp.asarray(logit(rng.uniform(0.02, 0.98, (n, m)))),
                        sensor=jnp.asarray(logit(rng.uniform(0.02, 0.98, (n, p)))),
                        damping=jnp.asarray(logit(zeta)),
                        log_tau=jnp.full((n,), np.log(float(base.control.tau))))


#: designs per vmapped block where :func:`needs_blocks` (jaxlib's batched LAPACK kernels
#: deadlock the XLA CPU intra-op pool for large batches; module docstring)
VMAP_BLOCK = 64


def needs_blocks() -> bool:
    """True on a CPU backend whose jaxlib (< 0.11) splits batched LAPACK calls over the
    intra-op pool and can deadlock (see the module docstring)."""
    import jaxlib

    major, minor = (int(x) for x in jaxlib.__version__.split(".")[:2])
    return jax.default_backend() == "cpu" and (major, minor) < (0, 11)


def batch_evaluator(base: Config, weights: LossWeights, *, block: int | None = -1):
    """Jitted batch evaluation returning the loss terms per design (one compilation).

    Args:
        block: designs per vmapped block inside ``jax.lax.map(..., batch_size=block)``;
            ``None`` vmaps the whole batch; the default picks :data:`VMAP_BLOCK` where
            :func:`needs_blocks`, else ``None``.
    """
    if block == -1:
        block = VMAP_BLOCK if needs_blocks() else None
    single = lambda prm: design_terms(prm, base, weights)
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


def evaluate_designs(params: DesignParams, base: Config, weights: LossWeights, *,
                     chunk_size: int = 1024, evaluator=None, shard: bool = True) -> dict:
    """Evaluate a batch of designs; returns a dict of (n,) NumPy arrays (loss terms).

    Args:
        params: batched :class:`DesignParams` (leading axis = designs). Under
            ``jax.distributed`` every process passes the same global batch (e.g. from
            :func:`random_designs` with one seed) and feeds only its own rows.
        base, weights: the fixed design and the loss weights.
        chunk_size: designs per compiled call (the last chunk is padded, so one
            compilation serves all chunks).
        evaluator: a :func:`batch_evaluator` to reuse (avoids recompiling).
        shard: shard each chunk over all devices when there are several.

    Returns:
        The terms of :func:`design_terms` per design, on every process.
    """
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: must be >= 1")
    f = evaluator or batch_evaluator(base, weights)
    mesh = _mesh() if shard else None
    if mesh is None and jax.process_count() > 1:
        raise ValueError("shard=False under jax.distributed: every process would need "
                         "the whole batch on its own devices")
    size = _chunk_size(n, chunk_size, mesh)
    outputs = []
    for start in range(0, n, size):
        chunk, k = _padded(params, start, size)
        outputs.append(_to_host(f(_to_devices(chunk, mesh)), k))
    return {key: np.concatenate([o[key] for o in outputs]) for key in outputs[0]}


def _certify_one(config: Config, target_damping) -> dict:
    """One fixed point: robust G and the LMI K (runs in a worker process)."""
    jax.config.update("jax_enable_x64", True)
    from jbeam.design import design_pof
    from jbeam.errors import JBeamError
    from jbeam.statespace import build_state_space

    try:
        ss = build_state_space(config)
        d = design_pof(ss, float(config.control.tau), config.control.N,
                       np.asarray(target_damping))
        return {"ok": True, **d.summary()}
    except JBeamError as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}


def certify_designs(params: DesignParams, base: Config, *, executor=None,
                    max_workers: int = 2) -> list[dict]:
    """Certified LMI designs for each of a batch of designs (host side, in parallel).

    Args:
        params: batched :class:`DesignParams`.
        base: the fixed design.
        executor: any ``concurrent.futures.Executor``; default a spawn-based
            ``ProcessPoolExecutor(max_workers)`` (fork is unsafe after JAX starts). On a
            cluster pass e.g. ``dask.distributed.Client(...).get_executor()`` (the
            ``distributed`` extra); configs and results are plain picklable objects.

    Returns:
        One dict per design: ``ok`` and the :meth:`PofDesign.summary` keys, or ``error``.
    """
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    configs = []
    for i in range(n):
        one = jax.tree_util.tree_map(lambda a: np.asarray(a[i]), params)
        cfg = config_from_params(one, base)
        cfg = jax.tree_util.tree_map(lambda a: np.asarray(a) if hasattr(a, "shape") else a,
                                     cfg)
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(
            cfg.control, tau=float(np.asarray(cfg.control.tau))))
        configs.append(cfg)
    own = executor is None
    if own:
        executor = concurrent.futures.ProcessPoolExecutor(
            max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [executor.submit(_certify_one, c, np.asarray(c.control.target_damping))
                   for c in configs]
        return [f.result() for f in futures]
    finally:
        if own:
            executor.shutdown()


def centres_of(params: DesignParams, base: Config) -> dict:
    """Physical design variables of (batched) params: centres [m], damping targets."""
    def physical(p):
        cfg = config_from_params(p, base)
        return {"actuator_centres": cfg.patches.actuator_centres,
                "sensor_centres": cfg.patches.sensor_centres,
                "target_damping": cfg.control.target_damping}

    f = jax.vmap(physical) if np.ndim(params.log_tau) else physical
    return {k: np.asarray(v) for k, v in f(params).items()}


def run_sweep(base: Config, n_designs: int, seed: int = 0, *, weights=None,
              chunk_size: int = 1024, top: int = 5) -> dict:
    """Random designs around ``base`` through the whole pipeline, timed.

    Returns ``{"n_designs", "compile_s", "designs_per_s", "best", "top", "n_devices",
    "n_processes", "r0"}``; ``designs_per_s`` is measured after compilation over the
    whole pipeline per design. Under ``jax.distributed`` every process runs this with
    the same arguments; the designs are split over all processes' devices and every
    process returns the same (gathered) result.
    """
    import time

    from jbeam.objective import calibrated_weights

    weights = calibrated_weights(base, weights)
    params = random_designs(base, n_designs, seed)
    mesh = _mesh()
    size = _chunk_size(n_designs, chunk_size, mesh)
    first = _to_devices(_padded(params, 0, size)[0], mesh)
    t0 = time.perf_counter()
    compiled = batch_evaluator(base, weights).lower(first).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = evaluate_designs(params, base, weights, chunk_size=size, evaluator=compiled)
    seconds = time.perf_counter() - t0
    loss = np.where(np.isfinite(out["loss"]), out["loss"], np.inf)
    order = np.argsort(loss)[:top]
    phys = centres_of(params, base)
    rows = [{"rank": k + 1, "index": int(i), "loss": float(loss[i]),
             "rho": float(out["rho"][i]), "peak_u_V": float(out["peak_u"][i]),
             "tip": float(out["tip"][i]),
             "actuator_centres_m": phys["actuator_centres"][i].tolist(),
             "sensor_centres_m": phys["sensor_centres"][i].tolist(),
             "target_damping": phys["target_damping"][i].tolist()}
            for k, i in enumerate(order)]
    return {"n_designs": int(n_designs), "compile_s": compile_s,
            "designs_per_s": n_designs / seconds, "best": rows[0], "top": rows,
            "n_devices": jax.device_count(), "n_processes": jax.process_count(),
            "r0": float(weights.r0)}
