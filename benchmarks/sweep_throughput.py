"""Sweep throughput: jbeam (jit, vmapped blocks) against a NumPy/SciPy loop.

The paper's synchronised tap (``timing = "sample"``) on the surrogate-gain route: the
work the issue-18 baseline (4 590 designs/s at batch 1024) measured. The phase-averaged
cost and the deployed gain routes: ``sweep_phase_averaged.py``.

Same work per design: FE -> modes -> state space -> ZOH -> Gamma_N -> G -> K surrogate ->
closed-loop loss. Both run in this process; results are cross-checked (column *max rel
diff*: the largest relative difference of the loss). Also: compile time, XLA's compiled
memory per design, and value_and_grad of the summed loss against the forward pass at one
batch size.

    python benchmarks/sweep_throughput.py [--sizes 1 64 1024 16384] [--grad-batch 1024]
"""

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from numpy_reference import beam_dict, design_loss, weights_dict  # noqa: E402

from jbeam.config import paper_config  # noqa: E402
from jbeam.design.objective import calibrated_weights, decode, default_space  # noqa: E402
from jbeam.search.sweep import batch_evaluator, evaluate_designs, random_designs  # noqa: E402


def physical_designs(P, base, space):
    """Decoded physical inputs of the NumPy reference, per design (host arrays)."""
    def one(p):
        patches, tau, frac, ratio = decode(p, base, space)
        return {"act": patches.actuator_centres, "sen": patches.sensor_centres,
                "tau": tau, "frac": frac, "ratio": ratio}

    return {k: np.asarray(v) for k, v in jax.vmap(one)(P).items()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 16384])
    ap.add_argument("--grad-batch", type=int, default=1024)
    ap.add_argument("--numpy-max", type=int, default=1024,
                    help="largest batch also run through the NumPy loop")
    args = ap.parse_args(argv)
    base = paper_config()
    w = calibrated_weights(base)
    bd, wd = beam_dict(base), weights_dict(w)
    N = int(base.control.N)
    space = default_space(base)
    print(f"designed modes {space.designed}, placed modes {space.placed} (0-based)")
    print(f"devices: {jax.devices()}")
    print(f"{'batch':>6} {'jbeam compile [s]':>18} {'jbeam [designs/s]':>18} "
          f"{'numpy [designs/s]':>18} {'ratio':>8} {'max rel diff':>13} "
          f"{'mem [KiB/design]':>17}")
    for n in args.sizes:
        P = random_designs(base, n, seed=n)
        chunk = min(n, 1024)
        t0 = time.perf_counter()
        f = batch_evaluator(base, w, gain="surrogate")
        first = jax.tree_util.tree_map(lambda a: a[:chunk], P)
        compiled = f.lower(first).compile()
        t_compile = time.perf_counter() - t0
        try:
            m = compiled.memory_analysis()
            mem = (m.temp_size_in_bytes + m.argument_size_in_bytes
                   + m.output_size_in_bytes) / chunk / 1024
        except Exception:  # not every backend reports it
            mem = float("nan")
        evaluate_designs(P, base, w, chunk_size=chunk, evaluator=compiled,   # warm-up
                         gain="surrogate")
        reps = max(1, int(2048 // n))
        t0 = time.perf_counter()
        for _ in range(reps):
            out = evaluate_designs(P, base, w, chunk_size=chunk, evaluator=compiled,
                                   gain="surrogate")
        t_jax = (time.perf_counter() - t0) / reps
        if n <= args.numpy_max:
            ph = physical_designs(P, base, space)
            t0 = time.perf_counter()
            ref = [design_loss(bd, ph["act"][i], ph["sen"][i], ph["frac"][i],
                               ph["ratio"][i], float(ph["tau"][i]), N, wd,
                               space.designed, space.placed) for i in range(n)]
            t_np = time.perf_counter() - t0
            loss_ref = np.array([r["loss"] for r in ref])
            diff = float(np.max(np.abs(out["loss"] - loss_ref) / np.abs(loss_ref)))
            np_rate = f"{n / t_np:18.1f}"
            ratio = f"{t_np / t_jax:8.1f}"
        else:
            np_rate, ratio, diff = f"{'-':>18}", f"{'-':>8}", float("nan")
        print(f"{n:>6} {t_compile:18.2f} {n / t_jax:18.1f} {np_rate} {ratio} {diff:13.2e} "
              f"{mem:17.1f}", flush=True)
    _grad_vs_forward(base, w, args.grad_batch)


def _grad_vs_forward(base, w, n):
    """value_and_grad of the summed loss over a batch against the forward pass."""
    from jbeam.design.objective import design_loss
    from jbeam.search.sweep import VMAP_BLOCK, needs_blocks

    P = random_designs(base, n, seed=1)
    block = VMAP_BLOCK if needs_blocks() else None
    total = lambda b: jnp.sum(jax.lax.map(lambda p: design_loss(p, base, w)[0], b,
                                          batch_size=block))
    times = {}
    for name, g in (("forward", jax.jit(total)),
                    ("value_and_grad", jax.jit(jax.value_and_grad(total)))):
        t0 = time.perf_counter()
        c = g.lower(P).compile()
        t_c = time.perf_counter() - t0
        jax.block_until_ready(c(P))
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(c(P))
            ts.append(time.perf_counter() - t0)
        times[name] = (t_c, sorted(ts)[1])
    (cf, tf), (cg, tg) = times["forward"], times["value_and_grad"]
    print(f"\nbatch {n}: forward {n / tf:.0f} designs/s (compile {cf:.1f} s), "
          f"value_and_grad {n / tg:.0f} designs/s (compile {cg:.1f} s): "
          f"ratio {tg / tf:.2f}", flush=True)


if __name__ == "__main__":
    main()
