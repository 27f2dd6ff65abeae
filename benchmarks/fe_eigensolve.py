"""The FE stage alone: banded assembly + structured eigensolve against dense and SciPy.

Per design: assemble K, M, H, P and find the r = 3 lowest bending modes (frequencies,
mass-normalised shapes, signs, selection, gap). Columns:

* ``jbeam subspace`` - block-tridiagonal Cholesky + inverse subspace iteration
  (``modal_model(..., method="subspace")``), jit(vmap) over the batch;
* ``jbeam dense`` - the Cholesky-reduced dense ``eigh`` (``method="dense"``);
* ``scipy`` - a plain loop: NumPy assembly of the same matrices and
  ``scipy.linalg.eigh(K, M, subset_by_index=[0, k-1])`` per design.

    python benchmarks/fe_eigensolve.py [--batches 1 64 1024 16384] [--n-el 8 32 128 512]
"""

import argparse
import dataclasses
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.model.assembly import assemble  # noqa: E402
from jbeam.model.modal import modal_model  # noqa: E402


def _config(n_el):
    base = paper_config()
    return dataclasses.replace(base, beam=dataclasses.replace(base.beam, n_elements=n_el),
                               patches=Patches(np.array([0.0375, 0.0875]),
                                               np.array([0.1375, 0.1875]), 0.025,
                                               smoothing=0.00625))


def _fe(method, base):
    def one(x):
        cfg = dataclasses.replace(base, patches=dataclasses.replace(
            base.patches, actuator_centres=x[:2], sensor_centres=x[2:]))
        mm = modal_model(assemble(cfg), 3, method=method)
        return mm.omega, mm.T
    return one


def _median_time(f, *a, reps=5):
    jax.block_until_ready(f(*a))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _scipy_loop(base, xs):
    f = jax.jit(lambda x: (lambda a: (a.K, a.M))(assemble(dataclasses.replace(
        base, patches=dataclasses.replace(base.patches, actuator_centres=x[:2],
                                          sensor_centres=x[2:])))))
    t = 0.0
    for x in xs:
        K, M = (np.asarray(m) for m in f(x))       # assembly not timed: eigh only
        t0 = time.perf_counter()
        sl.eigh(K, M, subset_by_index=[0, 7])
        t += time.perf_counter() - t0
    return t / len(xs)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 16384])
    ap.add_argument("--n-el", type=int, nargs="+", default=[8, 32, 128, 512])
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    print(f"devices: {jax.devices()}\n\nbatch sweep, n_el = 8 [us/design]")
    print(f"{'batch':>6} {'subspace':>10} {'dense':>10} {'compile sub [s]':>16} "
          f"{'compile dense [s]':>18}")
    base = _config(8)
    for b in args.batches:
        xs = jnp.asarray(np.sort(rng.uniform(0.0125, 0.1875, (b, 4)), axis=1))
        row = []
        for method in ("subspace", "dense"):
            f = jax.jit(jax.vmap(_fe(method, base)))
            t0 = time.perf_counter()
            f = f.lower(xs).compile()
            row.append((time.perf_counter() - t0, _median_time(f, xs) / b * 1e6))
        print(f"{b:>6} {row[0][1]:10.1f} {row[1][1]:10.1f} {row[0][0]:16.2f} "
              f"{row[1][0]:18.2f}", flush=True)
    print("\nmesh scaling, one design [ms]  (value_and_grad of sum(log omega) + sum(T^2))")
    print(f"{'n_el':>5} {'subspace fwd':>13} {'subspace grad':>14} {'dense fwd':>10} "
          f"{'dense grad':>11} {'scipy eigh':>11}")
    for n_el in args.n_el:
        base = _config(n_el)
        x = jnp.array([0.0375, 0.0875, 0.1375, 0.1875])
        row = []
        for method in ("subspace", "dense"):
            if method == "dense" and n_el > 128:
                row += [float("nan")] * 2
                continue
            one = _fe(method, base)
            scalar = lambda x: jnp.sum(jnp.log(one(x)[0])) + jnp.sum(one(x)[1] ** 2)
            row.append(_median_time(jax.jit(lambda x: one(x)[0]), x) * 1e3)
            row.append(_median_time(jax.jit(jax.value_and_grad(scalar)), x) * 1e3)
        t_sp = _scipy_loop(base, [x] * 3) * 1e3
        print(f"{n_el:>5} {row[0]:13.3f} {row[1]:14.3f} {row[2]:10.3f} {row[3]:11.3f} "
              f"{t_sp:11.3f}", flush=True)


if __name__ == "__main__":
    main()
