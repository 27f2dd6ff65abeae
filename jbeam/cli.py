"""The ``jbeam`` command line (SPEC §13).

User mistakes (bad config, bad option values) print one line to stderr and exit with
status 2; no traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _load(path):
    from jbeam.config import load_config, paper_config

    return load_config(path) if path else paper_config()


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _cmd_modes(args) -> int:
    import numpy as np

    from jbeam.assembly import assemble
    from jbeam.errors import ConfigError
    from jbeam.modal import modal_model

    config = _load(args.config)
    k = config.n_modes if args.n_modes is None else args.n_modes
    n_dof = 3 * config.beam.n_elements
    if k > n_dof:
        raise ConfigError(f"--n-modes={k}: must be <= {n_dof} (the model's DOFs)")
    full = modal_model(assemble(config), None)
    omega = np.asarray(full.omega[:k])
    kinds = ["axial" if a else "bending" for a in np.asarray(full.is_axial[:k])]
    freqs = (omega / (2 * np.pi)).tolist()
    if args.json:
        print(json.dumps({"freqs_hz": freqs, "kinds": kinds, "n_dof": n_dof}))
    else:
        print(f"{'mode':>4}  {'f [Hz]':>12}  {'omega [rad/s]':>14}  kind")
        for i, (f, w, kind) in enumerate(zip(freqs, omega, kinds), 1):
            print(f"{i:>4}  {f:12.4f}  {w:14.4f}  {kind}")
        print(f"({n_dof} DOFs, {config.beam.n_elements} elements)")
    return 0


def _print_design(res: dict) -> None:
    print(f"modes [Hz]       {', '.join(f'{f:.2f}' for f in res['freqs_hz'])}")
    print(f"tau, N           {res['tau']:g} s, {res['N']}   (controllability index nu = "
          f"{res['nu']})")
    print(f"rho(Phi+GC)      {res['rho_G']:.6f}")
    print(f"rho(Phi+G_N K C) {res['rho_K']:.6f}   (full-order model: "
          f"{res['rho_full_order']:.6f})")
    print(f"||K||            {res['norm_K']:.4g} V/V   LMI {res['lmi_status']} "
          f"({res['lmi_solver']}, {res['lmi_seconds']:.3f} s)")
    print(f"{'case':<6}{'settle y [s]':>24}{'peak |y| [V]':>26}")
    for case in ("open", "G", "K"):
        st = ", ".join(f"{v:.4g}" for v in res["settle_s"][case])
        pk = ", ".join(f"{v:.4g}" for v in res["peak_y"][case])
        print(f"{case:<6}{st:>24}{pk:>26}")
    print(f"peak |u| with K  {', '.join(f'{v:.4g}' for v in res['peak_u_K'])} V "
          f"(tip impulse {res['r0']:g} N s)")
    for note in res["notes"]:
        print(f"note: {note}")


def _cmd_design(args) -> int:
    from jbeam.evaluate import design_config

    res, _, _ = design_config(_load(args.config), saturate=getattr(args, "saturate", False))
    if args.out:
        out = _out_dir(args.out, "results/design")
        (out / "design.json").write_text(json.dumps(res, indent=1))
    if args.json:
        print(json.dumps(res))
    else:
        _print_design(res)
        if args.out:
            print(f"wrote {Path(args.out) / 'design.json'}")
    return 0


def _cmd_reproduce(args) -> int:
    from jbeam.reproduce import reproduce

    reproduce(_out_dir(args.out, "results/paper"), max_periods=args.max_periods)
    return 0


def _cmd_sweep(args) -> int:
    from jbeam.sweep import run_sweep

    res = run_sweep(_load(args.config), args.n_designs, args.seed)
    if args.json:
        print(json.dumps({k: res[k] for k in ("n_designs", "compile_s", "designs_per_s",
                                              "best")}))
        return 0
    print(f"{res['n_designs']} designs on {res['n_devices']} device(s): compile "
          f"{res['compile_s']:.1f} s, then {res['designs_per_s']:.0f} designs/s")
    print(f"{'rank':>4} {'loss':>10} {'rho':>8} {'peak u [V]':>11}  actuators [m]"
          f"        sensors [m]          damping targets")
    for r in res["top"]:
        fmt = lambda v: "[" + ", ".join(f"{x:.4f}" for x in v) + "]"
        print(f"{r['rank']:>4} {r['loss']:10.4g} {r['rho']:8.5f} {r['peak_u_V']:11.4g}  "
              f"{fmt(r['actuator_centres_m']):<20} {fmt(r['sensor_centres_m']):<20} "
              f"{fmt(r['target_damping'])}")
    print(f"(loss terms of jbeam.objective; tip impulse {res['r0']:g} N s)")
    return 0


def _cmd_optimize(args) -> int:
    from jbeam.optimise import OptimiseSettings, optimise_to_json

    settings = OptimiseSettings(steps=args.steps, n_max=args.n_max)
    path = optimise_to_json(_load(args.config), _out_dir(args.out, "results/optimize"),
                            settings=settings, resume=args.resume)
    res = json.loads(path.read_text())
    best, ex = res["best"], res["exhaustive"]
    if res["stopped"]:
        print(f"stopped early: {res['stopped']}")
    if best:
        print(f"best design: actuators {best['actuators']}, sensors {best['sensors']}, "
              f"N={best['N']}, damping targets "
              f"{', '.join(f'{z:.3f}' for z in best['target_damping'])}")
        print(f"  certified loss {best['certified_loss']:.4g} (G: {best['G_route']}), "
              f"rho_K {best['rho_K']:.5f}, peak u {', '.join(f'{v:.3g}' for v in best['peak_u_V'])}"
              f" V for a {best['r0']:g} N s tap")
    eb = ex["best"]
    print(f"exhaustive ({ex['n_layouts']} layouts, N={ex['N']}): best actuators "
          f"{eb['actuators']}, sensors {eb['sensors']}, surrogate loss "
          f"{eb['surrogate_loss']:.4g}; base layout ranks {ex['base_layout']['rank']}")
    print(f"wrote {path}")
    return 0


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jbeam", description="Periodic-output-feedback vibration control of smart "
        "Timoshenko sandwich beams, differentiable in JAX.")
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("jbeam")
    except PackageNotFoundError:  # running from a source tree
        ver = "unknown"
    parser.add_argument("--version", action="version", version=f"jbeam {ver}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("modes", help="natural frequencies of the clamped beam")
    p.add_argument("--config", metavar="F", help="TOML configuration (default: the paper)")
    p.add_argument("--n-modes", type=_positive_int, metavar="K",
                   help="number of modes to list (default: [model].n_modes)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_modes)

    p = sub.add_parser("design", help="state space, POF design and closed-loop metrics")
    p.add_argument("--config", metavar="F", help="TOML configuration (default: the paper)")
    p.add_argument("--out", metavar="DIR", help="also write DIR/design.json")
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument("--saturate", action="store_true",
                   help="also simulate K with the drive clipped at [actuators].voltage_limit")
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser("reproduce", help="reproduce the paper: report.md, results.json, "
                       "figures")
    p.add_argument("--out", metavar="DIR", default="results/paper",
                   help="output directory (default: results/paper)")
    p.add_argument("--max-periods", type=_positive_int, metavar="P",
                   help="cap on the simulated tau periods (quick runs)")
    p.set_defaults(func=_cmd_reproduce)

    p = sub.add_parser("optimize", help="gradient design of placement and poles")
    p.add_argument("--config", metavar="F", help="TOML configuration (default: the paper)")
    p.add_argument("--out", metavar="DIR", default="results/optimize",
                   help="output directory (default: results/optimize)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.pkl")
    p.add_argument("--steps", type=_positive_int, default=30, metavar="S",
                   help="Adam steps per N stage (default 30)")
    p.add_argument("--n-max", type=_positive_int, default=None, metavar="N",
                   help="largest N searched, from nu (default: [control].N)")
    p.set_defaults(func=_cmd_optimize)

    p = sub.add_parser("sweep", help="random designs through the batched pipeline")
    p.add_argument("--config", metavar="F", help="TOML configuration (default: the paper)")
    p.add_argument("--n-designs", type=_positive_int, default=1024, metavar="K",
                   help="number of random designs (default 1024)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jbeam`` console script; returns the exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    _enable_x64()
    from jbeam.errors import JBeamError

    try:
        return args.func(args)
    except JBeamError as exc:
        print(f"jbeam {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jbeam {args.command}: interrupted", file=sys.stderr)
        return 130


def _out_dir(path: str | None, default: str) -> Path:
    out = Path(path or default)
    out.mkdir(parents=True, exist_ok=True)
    return out
