"""The cost's small discrete Lyapunov solves in a batch: Kronecker solve vs doubling.

``P = M^T P M + W`` for a batch of stable n x n loops (n = 6: the 3-mode model; two
right-hand sides, W_tip and W_u, as in ``closed_loop_loss``), forward and
``value_and_grad`` of ``sum(P * X)``, against SciPy's ``solve_discrete_lyapunov``:

* ``kron``: ``jnp.linalg.solve(I - kron(M^T, M^T), vec W)`` (``lyapunov_sum`` before
  issue 18's last session; one LAPACK LU of n^2 x n^2 per design);
* ``symmetric``: today's ``jbeam.design.objective.lyapunov_sum``, the same system on the
  n (n + 1) / 2 unknowns of the symmetric P (one LU of 21 x 21 for n = 6);
* ``doubling``: Smith's iteration ``P <- P + A^T P A, A <- A A`` for a fixed number of
  steps (``2^steps`` periods summed; every term PSD for PSD W), matmuls only.

    python benchmarks/lyapunov_batch.py [--batch 1024] [--n 6] [--steps 24]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

from jbeam.control.arrival import discrete_lyapunov_doubling  # noqa: E402
from jbeam.design.objective import lyapunov_sum  # noqa: E402


def loops(batch: int, n: int, seed: int = 0):
    """Random stable loops with spectral radius in [0.9, 0.999] and PSD weights."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((batch, n, n))
    rho = np.max(np.abs(np.linalg.eigvals(M)), axis=1)
    M *= (rng.uniform(0.9, 0.999, batch) / rho)[:, None, None]
    G = rng.standard_normal((batch, 2, n, n))
    W = G @ np.swapaxes(G, -1, -2)
    X = rng.standard_normal((batch, n, n))
    return M, W, X @ np.swapaxes(X, -1, -2)


def kron_solve(M, W):
    """The full Kronecker solve (the library's before issue 18's last session)."""
    n = M.shape[0]
    lhs = jnp.eye(n * n, dtype=M.dtype) - jnp.kron(M.T, M.T)
    return jnp.linalg.solve(lhs, W.reshape(-1, n * n).T).T.reshape(W.shape)


def timed(f, *args, reps=5):
    c = jax.jit(f).lower(*args).compile()
    jax.block_until_ready(c(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(c(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--steps", type=int, default=24)
    args = ap.parse_args(argv)
    M, W, X = loops(args.batch, args.n)
    ref = np.stack([[sl.solve_discrete_lyapunov(M[i].T, W[i, k]) for k in range(2)]
                    for i in range(args.batch)])
    solvers = {"kron": kron_solve, "symmetric": lambda m, w: lyapunov_sum(m, w),
               "doubling": lambda m, w: discrete_lyapunov_doubling(m, w, steps=args.steps)}
    print(f"batch {args.batch}, n = {args.n}, doubling steps {args.steps}; us per design")
    print(f"{'solver':>9} {'forward':>9} {'value_and_grad':>15} {'max rel err vs SciPy':>21}")
    for name, solve in solvers.items():
        fwd = jax.vmap(solve)
        loss = lambda m, w, x: jnp.sum(fwd(m, w) * x[:, None])
        vg = jax.value_and_grad(loss)
        P = np.asarray(jax.jit(fwd)(M, W))
        err = float(np.max(np.abs(P - ref)) / np.max(np.abs(ref)))
        t_f = timed(fwd, M, W)
        t_g = timed(vg, M, W, X)
        print(f"{name:>9} {1e6 * t_f / args.batch:9.2f} {1e6 * t_g / args.batch:15.2f} "
              f"{err:21.2e}", flush=True)


if __name__ == "__main__":
    main()
