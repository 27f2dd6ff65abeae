"""LMI solve time (cvxpy + Clarabel) of the POF gain against N, paper beam, tau = 4 ms.

    python benchmarks/lmi_vs_N.py [--N 3 5 10 20 40]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jbeam.config import paper_config  # noqa: E402
from jbeam.control.pof_design import design_pof  # noqa: E402
from jbeam.model.statespace import build_state_space  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, nargs="+", default=[3, 5, 10, 20, 40])
    args = ap.parse_args(argv)
    ss = build_state_space(paper_config())
    print(f"{'N':>4} {'K size':>7} {'LMI solve [s]':>14} {'total design [s]':>17} "
          f"{'norm K':>11} {'rho_K':>9} {'status':>8}")
    for N in args.N:
        t0 = time.perf_counter()
        d = design_pof(ss, 0.004, N, np.array([0.05, 0.05, 0.05]))
        total = time.perf_counter() - t0
        print(f"{N:>4} {d.K.size:>7} {d.lmi.seconds:14.4f} {total:17.3f} "
              f"{d.lmi.norm_K:11.4g} {d.lmi.rho_K:9.6f} {d.lmi.status:>8}", flush=True)


if __name__ == "__main__":
    main()
