"""Reproduce Manjunath & Bandyopadhyay number by number (SPEC §9); same as `jbeam reproduce`.

    python experiments/reproduce_paper.py [--out DIR] [--max-periods P]

Writes report.md, results.json and PNG figures (default: results/paper/).
"""

from __future__ import annotations

import argparse

import jax

jax.config.update("jax_enable_x64", True)

from jbeam.io.reproduce import reproduce  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/paper", help="output directory")
    parser.add_argument("--max-periods", type=int, default=None,
                        help="cap on simulated tau periods (quick runs)")
    args = parser.parse_args(argv)
    return reproduce(args.out, max_periods=args.max_periods)


if __name__ == "__main__":
    main()
