"""Gradient cost and mesh scaling of the design loss (one design).

* value_and_grad against the forward pass, and against central finite differences over
  all design parameters (2 forward passes per parameter), for the paper's beam;
* time per design and compiled temporary memory (XLA's memory analysis), forward and
  gradient, for n_el in {8, 32, 128, 512}; the NumPy/SciPy forward as the reference.

    python benchmarks/gradient_and_scaling.py [--n-el 8 32 128 512]
"""

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from numpy_reference import beam_dict, weights_dict  # noqa: E402
from numpy_reference import design_loss as np_loss  # noqa: E402

from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.design.objective import (  # noqa: E402
    calibrated_weights,
    decode,
    default_space,
    design_loss,
    params_from_config,
)


def _time(f, *a, reps=20):
    jax.block_until_ready(f(*a))
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(f(*a))
    return (time.perf_counter() - t0) / reps


def _mem(jitted, *a):
    try:
        m = jitted.lower(*a).compile().memory_analysis()
        return (m.temp_size_in_bytes + m.output_size_in_bytes) / 2**20
    except Exception:  # not every backend reports it
        return float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-el", type=int, nargs="+", default=[8, 32, 128, 512])
    args = ap.parse_args(argv)
    print(f"devices: {jax.devices()}\n")
    print(f"{'n_el':>5} {'compile fwd [s]':>15} {'compile grad [s]':>16} {'fwd [ms]':>9} "
          f"{'grad [ms]':>10} {'grad/fwd':>9} {'FD [ms]':>9} {'FD/grad':>8} "
          f"{'mem fwd [MiB]':>13} {'mem grad [MiB]':>14} {'numpy fwd [ms]':>14}")
    for n_el in args.n_el:
        base = paper_config()
        beam = dataclasses.replace(base.beam, n_elements=n_el)
        l = float(beam.length) / n_el
        patches = Patches(np.array([0.0375, 0.0875]), np.array([0.1375, 0.1875]), 0.025,
                          smoothing=0.25 * 0.025)
        base = dataclasses.replace(base, beam=beam, patches=patches)
        del l
        w = calibrated_weights(base)
        p0 = params_from_config(base)
        fwd = jax.jit(lambda p: design_loss(p, base, w)[0])
        vg = jax.jit(jax.value_and_grad(lambda p: design_loss(p, base, w)[0]))
        t0 = time.perf_counter()
        jax.block_until_ready(fwd(p0))
        c_fwd = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(vg(p0))
        c_grad = time.perf_counter() - t0
        reps = 20 if n_el <= 128 else 3
        t_f, t_g = _time(fwd, p0, reps=reps), _time(vg, p0, reps=reps)
        n_params = sum(np.size(x) for x in jax.tree_util.tree_leaves(p0)) - 1  # no log_tau
        t_fd = 2 * n_params * t_f
        bd, wd = beam_dict(base), weights_dict(w)
        t0 = time.perf_counter()
        space = default_space(base)
        pt, tau, frac, ratio = decode(p0, base, space)
        for _ in range(max(1, reps // 4)):
            np_loss(bd, np.asarray(pt.actuator_centres), np.asarray(pt.sensor_centres),
                    np.asarray(frac), np.asarray(ratio), float(tau), int(base.control.N), wd,
                    space.designed, space.placed)
        t_np = (time.perf_counter() - t0) / max(1, reps // 4)
        print(f"{n_el:>5} {c_fwd:15.2f} {c_grad:16.2f} {1e3 * t_f:9.3f} {1e3 * t_g:10.3f} "
              f"{t_g / t_f:9.2f} {1e3 * t_fd:9.3f} {t_fd / t_g:8.1f} {_mem(fwd, p0):13.2f} "
              f"{_mem(vg, p0):14.2f} {1e3 * t_np:14.2f}", flush=True)


if __name__ == "__main__":
    main()
