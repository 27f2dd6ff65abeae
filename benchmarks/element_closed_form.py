"""Assembly time per design: the closed-form element against the inverse-based one.

    python benchmarks/element_closed_form.py [--batch 1024] [--n-el 8 512] [--reps 7]

"before" is the element as first written (``jbeam/model/element.py`` at 39d8e5b, copied
below): per element the 6 x 6 nodal matrix of the interpolation is inverted (a batched
LAPACK call) and K_e, M_e are integrated by 5-point Gauss-Legendre. "after" is today's
closed form. Both run through the same :func:`jbeam.model.assembly.assemble` (the element is
swapped in ``jbeam.model.assembly``'s namespace while the program is traced), on random patch
layouts of the paper's beam, in blocks of 64 designs by ``jax.lax.map`` as the sweep runs
on CPU. The program returns the banded K and M (``K_bands``, ``M_bands``) and H, P - not
the dense K, M, which at n_el = 512 would be 19 MB per design and are not element work.
Also timed: the element matrices alone (laminates + K_e, M_e of each design's n_el
elements at random core fractions, same blocks). Medians of ``--reps`` timed runs after a
warm-up; compile times separately; "ratio" is before / after; "max rel diff" is the
largest max-norm relative difference of any output array between the two routes.
"""

import argparse
import dataclasses
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jbeam.model.assembly  # noqa: E402
from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.model.element import element_matrices  # noqa: E402
from jbeam.model.laminate import sandwich_laminate  # noqa: E402

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)


def inverse_element_matrices(lam, l):
    """The element before the closed form (6 x 6 inverse + 5-point Gauss per element)."""
    gamma0 = lam.B11 / lam.A11
    eta = (lam.D11 - lam.B11**2 / lam.A11) / lam.A55
    z, o = jnp.zeros_like(l), jnp.ones_like(l)
    T = jnp.linalg.inv(jnp.array([
        [o, z, z, z, z, z], [z, z, o, z, z, z], [z, z, z, -o, z, -6 * eta],
        [o, l, z, z, z, 3 * gamma0 * l**2], [z, z, o, l, l**2, l**3],
        [z, z, z, -o, -2 * l, -6 * eta - 3 * l**2]]))
    D = jnp.array([[lam.A11, lam.B11, 0.0], [lam.B11, lam.D11, 0.0], [0.0, 0.0, lam.A55]])
    inertia = jnp.array([[lam.I1, 0.0, lam.I2], [0.0, lam.I1, 0.0], [lam.I2, 0.0, lam.I3]])
    K = jnp.zeros((6, 6), D.dtype)
    M = jnp.zeros((6, 6), D.dtype)
    for xi, wi in zip(_GAUSS_X, _GAUSS_W):
        x = 0.5 * l * (xi + 1.0)
        zx = jnp.zeros_like(x)
        Bx = jnp.array([[zx, 1 + zx, zx, zx, zx, 6 * gamma0 * x],
                        [zx, zx, zx, zx, -2 + zx, -6 * x],
                        [zx, zx, zx, zx, zx, -6 * eta + zx]]) @ T
        Nx = jnp.array([[1 + zx, x, zx, zx, zx, 3 * gamma0 * x**2],
                        [zx, zx, 1 + zx, x, x**2, x**3],
                        [zx, zx, zx, -1 + zx, -2 * x, -6 * eta - 3 * x**2]]) @ T
        K = K + 0.5 * l * wi * Bx.T @ D @ Bx
        M = M + 0.5 * l * wi * Nx.T @ inertia @ Nx
    return 0.5 * (K + K.T), 0.5 * (M + M.T)


ROUTES = {"before (inverse)": inverse_element_matrices, "after (closed form)": element_matrices}


def _median_time(f, *a, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2]


def _compiled(fun, *a):
    """(compiled fun, compile time [s]): traced now, so the element in use now is kept."""
    t0 = time.perf_counter()
    f = jax.jit(fun).lower(*a).compile()
    return f, time.perf_counter() - t0


def _programs(base, element, centres, fractions):
    """The assembly and the element-only program of one route, compiled, with times."""
    l = float(base.beam.length) / base.beam.n_elements

    def assembly(c):
        patches = Patches(c[:2], c[2:], base.patches.length, base.patches.smoothing)
        asm = jbeam.model.assembly.assemble(dataclasses.replace(base, patches=patches))
        return asm.K_bands, asm.M_bands, asm.H, asm.P

    def elements(f):                                  # (n_el,) core fractions
        lam = jax.vmap(lambda f: sandwich_laminate(base.beam, f))(f)
        return jax.vmap(element)(lam, jnp.full(f.shape, l))

    jbeam.model.assembly.element_matrices = element      # assemble() looks it up when traced
    try:
        return {"assembly": _compiled(lambda c: jax.lax.map(assembly, c, batch_size=64),
                                      centres),
                "element": _compiled(lambda f: jax.lax.map(elements, f, batch_size=64),
                                     fractions)}
    finally:
        jbeam.model.assembly.element_matrices = element_matrices


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--n-el", type=int, nargs="+", default=[8, 512])
    ap.add_argument("--reps", type=int, default=7)
    args = ap.parse_args(argv)
    print(f"devices: {jax.devices()}, batch {args.batch}, median of {args.reps}\n")
    head = (f"{'n_el':>5} {'stage':<9} {'route':<20} {'compile [s]':>11} "
            f"{'us/design':>10} {'ratio':>7} {'max rel diff':>12}")
    print(head)
    rng = np.random.default_rng(0)
    for n_el in args.n_el:
        base = paper_config()
        base = dataclasses.replace(base, beam=dataclasses.replace(base.beam, n_elements=n_el))
        L, lp = float(base.beam.length), float(base.patches.length)
        centres = jnp.asarray(rng.uniform(lp / 2, L - lp / 2, size=(args.batch, 4)))
        fractions = jnp.asarray(rng.uniform(0.0, 1.0, size=(args.batch, n_el)))
        results = {}
        for name, element in ROUTES.items():
            results[name] = {}
            for stage, (f, c) in _programs(base, element, centres, fractions).items():
                x = centres if stage == "assembly" else fractions
                out = jax.block_until_ready(f(x))
                results[name][stage] = out, c, _median_time(f, x, reps=args.reps)
        before = results[next(iter(ROUTES))]
        for stage in ("assembly", "element"):
            out_b, _, t_b = before[stage]
            for name, res in results.items():
                out, c, t = res[stage]
                diff = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))
                           for a, b in zip(jax.tree_util.tree_leaves(out),
                                           jax.tree_util.tree_leaves(out_b), strict=True))
                print(f"{n_el:>5} {stage:<9} {name:<20} {c:11.2f} {1e6 * t / args.batch:10.1f} "
                      f"{t_b / t:7.2f} {diff:12.2e}", flush=True)

if __name__ == "__main__":
    main()
