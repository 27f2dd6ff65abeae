"""Batched design sweeps: jit/vmap, chunking, sharding over devices, LMIs in an executor.

* :func:`evaluate_designs` runs the whole differentiable pipeline (FE -> modes -> state
  space -> discretise -> G -> K surrogate -> closed-loop loss) over a batch of
  :class:`~jbeam.objective.DesignParams` with ``jax.jit(jax.vmap(...))``, in chunks of
  ``chunk_size`` (memory stays bounded for any batch size; large vmapped gradients through
  the Cholesky-reduced eigensolve have hung on CPU, PITFALLS 10). With more than one
  device, each chunk is sharded over a 1-D ``Mesh`` of all devices along the batch axis
  (``NamedSharding(mesh, P("designs"))``); the same code runs on several GPUs/TPUs, and
  across hosts after ``jax.distributed.initialize()``.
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
from jbeam.objective import DesignParams, LossWeights, config_from_params, design_loss

__all__ = ["random_designs", "evaluate_designs", "certify_designs", "batch_evaluator",
           "run_sweep", "centres_of"]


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


#: designs per vmapped block inside a chunk; jit(vmap) of the pipeline hangs on this CPU
#: for blocks above ~128 designs (measured: 128 fine, 160 hangs; PITFALLS 10)
VMAP_BLOCK = 64


def batch_evaluator(base: Config, weights: LossWeights, *, block: int = VMAP_BLOCK):
    """Jitted batch evaluation returning the loss terms per design (one compilation).

    Inside, ``jax.lax.map(..., batch_size=block)``: vmapped blocks of ``block`` designs
    run in sequence, which is ``jit(vmap(design_loss))`` for batches up to ``block``.
    """
    single = lambda prm: design_loss(prm, base, weights)[1]
    return jax.jit(lambda batch: jax.lax.map(single, batch, batch_size=block))


def _mesh():
    devices = np.asarray(jax.devices())
    return Mesh(devices, ("designs",)) if devices.size > 1 else None


def evaluate_designs(params: DesignParams, base: Config, weights: LossWeights, *,
                     chunk_size: int = 1024, evaluator=None, shard: bool = True) -> dict:
    """Evaluate a batch of designs; returns a dict of (n,) NumPy arrays (loss terms).

    Args:
        params: batched :class:`DesignParams` (leading axis = designs).
        base, weights: the fixed design and the loss weights.
        chunk_size: designs per compiled call (the last chunk is padded, so one
            compilation serves all chunks).
        evaluator: a :func:`batch_evaluator` to reuse (avoids recompiling).
        shard: shard each chunk over all devices when there are several.
    """
    n = int(jax.tree_util.tree_leaves(params)[0].shape[0])
    if chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size}: must be >= 1")
    f = evaluator or batch_evaluator(base, weights)
    mesh = _mesh() if shard else None
    size = min(chunk_size, n)
    if mesh is not None:
        size = -(-size // mesh.size) * mesh.size          # divisible by the device count
    outputs = []
    for start in range(0, n, size):
        chunk = jax.tree_util.tree_map(lambda a: a[start:start + size], params)
        k = int(jax.tree_util.tree_leaves(chunk)[0].shape[0])
        if k < size:   # pad with copies of the first design
            chunk = jax.tree_util.tree_map(
                lambda a: jnp.concatenate([a, jnp.repeat(a[:1], size - k, axis=0)]), chunk)
        if mesh is not None:
            chunk = jax.device_put(chunk, NamedSharding(mesh, PartitionSpec("designs")))
        out = f(chunk)
        outputs.append({key: np.asarray(v)[:k] for key, v in out.items()})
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
            ``ProcessPoolExecutor(max_workers)`` (fork is unsafe after JAX starts).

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

    Returns ``{"n_designs", "compile_s", "designs_per_s", "best", "top"}``;
    ``designs_per_s`` is measured after compilation over the whole pipeline per design.
    """
    import time

    from jbeam.objective import calibrated_weights

    weights = calibrated_weights(base, weights)
    params = random_designs(base, n_designs, seed)
    size = min(chunk_size, n_designs)
    mesh = _mesh()
    if mesh is not None:
        size = -(-size // mesh.size) * mesh.size
    first = jax.tree_util.tree_map(lambda a: jnp.concatenate(
        [a[:size], jnp.repeat(a[:1], max(0, size - a.shape[0]), axis=0)]), params)
    if mesh is not None:
        first = jax.device_put(first, NamedSharding(mesh, PartitionSpec("designs")))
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
            "n_devices": jax.device_count(), "r0": float(weights.r0)}
