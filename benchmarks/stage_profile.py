"""Where the sweep's time goes: the batched pipeline cut after each stage, timed.

    python benchmarks/stage_profile.py [--batch 256]

The "+ subspace eigensolve" row replaces the dense eigh row (both are cut after the FE
stage; its step is against the assembly row); the state-space row onwards uses what
``modal_model``'s ``method="auto"`` picks (at the paper's 8 elements the subspace
iteration on the dense matrices, from the cold start: the sweep's warm start,
``modal.reference_start``, is not passed here), and its step is against the dense eigh
row.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from jbeam.config import paper_config  # noqa: E402
from jbeam.control.discretise import sampled_systems  # noqa: E402
from jbeam.control.injection import parametric_injection_gain  # noqa: E402
from jbeam.control.pof import pof_gain_surrogate  # noqa: E402
from jbeam.design.objective import calibrated_weights, closed_loop_loss, config_from_params  # noqa: E402
from jbeam.model.assembly import assemble  # noqa: E402
from jbeam.model.modal import generalised_eigh, modal_model  # noqa: E402
from jbeam.model.statespace import build_state_space  # noqa: E402
from jbeam.search.sweep import random_designs  # noqa: E402

STAGES = ["FE assembly (K, M, H, P)", "+ Cholesky-reduced eigh", "+ subspace eigensolve",
          "state space (modes, signs, A..E)", "+ tau/delta ZOH, Gamma_N", "+ parametric G",
          "+ K surrogate", "+ closed-loop loss"]


def pipeline(p, base, w, upto):
    cfg = config_from_params(p, base)
    if upto < 3:
        asm = assemble(cfg)
        if upto == 0:
            return jnp.sum(asm.K) + jnp.sum(asm.M) + jnp.sum(asm.H) + jnp.sum(asm.P)
        if upto == 1:
            lam, Phi = generalised_eigh(asm.K, asm.M)
            return jnp.sum(lam) + jnp.sum(Phi)
        mm = modal_model(asm, cfg.n_modes, method="subspace")
        return jnp.sum(mm.omega) + jnp.sum(mm.T)
    upto -= 3
    ss = build_state_space(cfg)
    if upto == 0:
        return jnp.sum(ss.A) + jnp.sum(ss.B)
    sy = sampled_systems(ss.A, ss.B, cfg.control.tau, cfg.control.N)
    if upto == 1:
        return jnp.sum(sy.Gamma_N) + jnp.sum(sy.Phi_tau)
    G = parametric_injection_gain(sy.Phi_tau, ss.C, ss.omega, ss.zeta,
                                  cfg.control.target_damping, cfg.control.tau)
    if upto == 2:
        return jnp.sum(G)
    K = pof_gain_surrogate(sy.Gamma_N, G)
    if upto == 3:
        return jnp.sum(K)
    return closed_loop_loss(ss, sy, K, w)[0]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args(argv)
    base = paper_config()
    w = calibrated_weights(base)
    P = random_designs(base, args.batch, 0)
    rows = []
    print(f"{'stage':<28} {'cumulative [us/design]':>23} {'this stage':>11}")
    for k, name in enumerate(STAGES):
        # each row's step is against the row it extends (the subspace row extends
        # the assembly row; the state-space row the dense eigh row)
        prev = 0.0 if k == 0 else rows[{2: 0, 3: 1}.get(k, k - 1)]
        f = jax.jit(lambda b, k=k: jax.lax.map(lambda p: pipeline(p, base, w, k), b,
                                               batch_size=64))
        jax.block_until_ready(f(P))
        ts = []
        for _ in range(7):
            t0 = time.perf_counter()
            jax.block_until_ready(f(P))
            ts.append(time.perf_counter() - t0)
        us = sorted(ts)[3] / args.batch * 1e6          # median of 7
        print(f"{name:<28} {us:23.1f} {us - prev:11.1f}", flush=True)
        rows.append(us)


if __name__ == "__main__":
    main()
