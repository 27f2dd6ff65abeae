"""Mesh convergence with fixed physical patches (issue 11 item 1, SPEC §14).

The paper's beam and layout (actuators at 0.0375 and 0.0875 m, sensors at 0.1375 and
0.1875 m, 0.025 m long - the shorthand ``[2, 4]`` / ``[6, 8]`` on the 8-cell layout grid)
on meshes of n_el = 8 ... 256 elements: the patches do not move, so the first three
bending frequencies converge. With ``--design`` each mesh up to ``--design-max`` elements
is also designed (``jbeam.design.evaluate.design_config``) and its rho_K and open-loop / K tip
energies are reported; a mesh whose design fails reports why.

    python experiments/mesh_convergence.py [--out DIR] [--elements 8 16 ...] [--design]

Writes ``DIR/mesh_convergence.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jbeam.config import config_from_dict  # noqa: E402
from jbeam.model.statespace import build_state_space  # noqa: E402


def frequencies_hz(config) -> list[float]:
    """The retained bending frequencies [Hz] of ``config``."""
    return (np.asarray(build_state_space(config).omega) / (2 * np.pi)).tolist()


def design_numbers(config) -> dict:
    """rho_K, the full-order rho and the tip energies of the designed loop, or the error."""
    from jbeam.design.evaluate import design_config

    try:
        res, _, _ = design_config(config)
    except Exception as exc:  # noqa: BLE001 - reported, not hidden
        return {"error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"}
    tip = res.get("tip_energy", {})
    return {"rho_K": res.get("rho_K"), "rho_full_order": res.get("rho_full_order"),
            "tip_energy_open": tip.get("open"), "tip_energy_K": tip.get("K"),
            "certified": res.get("certified"), "reasons": res.get("reasons")}


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/mesh_convergence")
    parser.add_argument("--elements", type=int, nargs="+",
                        default=[8, 16, 32, 64, 128, 256])
    parser.add_argument("--design", action="store_true",
                        help="also design each mesh (rho_K, tip energy)")
    parser.add_argument("--design-max", type=int, default=64,
                        help="largest mesh designed with --design")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    rows = []
    for n in args.elements:
        cfg = config_from_dict({"beam": {"n_elements": n}})
        t0 = time.perf_counter()
        row = {"n_elements": n, "freqs_hz": frequencies_hz(cfg),
               "actuator_centres_m": np.asarray(cfg.patches.actuator_centres).tolist(),
               "sensor_centres_m": np.asarray(cfg.patches.sensor_centres).tolist(),
               "patch_length_m": float(cfg.patches.length)}
        if args.design and n <= args.design_max:
            row.update(design_numbers(cfg))
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
    ref = np.asarray(rows[-1]["freqs_hz"])
    for row in rows:
        row["relative_to_finest"] = (np.asarray(row["freqs_hz"]) / ref - 1).tolist()
    path = out / "mesh_convergence.json"
    path.write_text(json.dumps({"rows": rows, "reference": f"n_el = {rows[-1]['n_elements']}"},
                               indent=1))

    print("| n_el | f1 [Hz] | f2 [Hz] | f3 [Hz] | vs finest (1, 2, 3) | rho_K | tip energy "
          "open / K |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        f = row["freqs_hz"]
        rel = ", ".join(f"{100 * v:+.3f} %" for v in row["relative_to_finest"])
        if "error" in row:
            design = f"design failed: {row['error'][:60]} | |"
        elif "rho_K" in row:
            design = (f"{row['rho_K']:.5f} | {row['tip_energy_open']:.3g} / "
                      f"{row['tip_energy_K']:.3g} |")
        else:
            design = "- | - |"
        print(f"| {row['n_elements']} | {f[0]:.3f} | {f[1]:.3f} | {f[2]:.3f} | {rel} | "
              f"{design}")
    return path


if __name__ == "__main__":
    main()
