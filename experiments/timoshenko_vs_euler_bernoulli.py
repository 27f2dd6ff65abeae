"""How wrong is Euler-Bernoulli as the beam thickens? (SPEC §3, issue 2).

The paper's sandwich section (steel faces, PZT core along the whole length) as a
cantilever of fixed thickness h = 3 mm and length L = (L/h) h for L/h from 100 down to 3.
Timoshenko frequencies come from jbeam's exact element (shear and rotary inertia);
Euler-Bernoulli frequencies from the analytic ``(beta_n L)^2 sqrt(D11 / (I1 L^4))``.

    python experiments/timoshenko_vs_euler_bernoulli.py [--out DIR] [--points K]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jbeam.config import Patches, paper_config  # noqa: E402
from jbeam.model.assembly import assemble  # noqa: E402
from jbeam.model.laminate import sandwich_laminate  # noqa: E402
from jbeam.model.modal import modal_model  # noqa: E402

#: beta_n L of a clamped-free Euler-Bernoulli beam (roots of cos x cosh x = -1)
BETA_L = np.array([1.8751040687, 4.6940911330, 7.8547574382])


def frequency_errors(slenderness, n_elements: int = 40, n_modes: int = 3):
    """Relative error ``(f_EB - f_T) / f_T`` per slenderness (rows) and mode (columns)."""
    base = paper_config()
    h = 3e-3
    rows = []
    for s in slenderness:
        beam = dataclasses.replace(base.beam, length=float(s) * h, n_elements=n_elements)
        # patches covering every element: a uniform piezo core
        l = beam.length / n_elements
        centres = (np.arange(n_elements) + 0.5) * l
        cfg = dataclasses.replace(base, beam=beam, patches=Patches(centres, np.zeros(0), l),
                                  control=dataclasses.replace(base.control,
                                                              target_damping=np.full(n_modes,
                                                                                     0.05)),
                                  n_modes=n_modes)
        omega_t = np.asarray(modal_model(assemble(cfg), n_modes).omega)
        lam = sandwich_laminate(beam, jnp.asarray(1.0))
        omega_eb = BETA_L[:n_modes] ** 2 * np.sqrt(float(lam.D11) / (float(lam.I1)
                                                                      * beam.length**4))
        rows.append((omega_eb - omega_t) / omega_t)
    return np.array(rows)


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/timoshenko_vs_eb", help="output directory")
    parser.add_argument("--points", type=int, default=25, help="number of L/h values")
    parser.add_argument("--n-elements", type=int, default=40)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    slenderness = np.geomspace(100, 3, args.points)
    err = frequency_errors(slenderness, args.n_elements)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for k in range(err.shape[1]):
        ax.loglog(slenderness, 100 * err[:, k], "o-", ms=3, label=f"mode {k + 1}")
    ax.invert_xaxis()
    ax.set_xlabel("slenderness L/h [-]")
    ax.set_ylabel("Euler-Bernoulli over-estimate of f [%]")
    ax.set_title("Euler-Bernoulli vs Timoshenko: sandwich cantilever, h = 3 mm")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = out / "timoshenko_vs_euler_bernoulli.png"
    fig.savefig(png, dpi=150)
    plt.close(fig)
    (out / "timoshenko_vs_euler_bernoulli.json").write_text(json.dumps(
        {"slenderness": slenderness.tolist(), "relative_error": err.tolist()}, indent=1))
    print(f"wrote {png}")
    return png


if __name__ == "__main__":
    main()
