"""A :class:`~jbeam.config.build.Config` back to plain values and TOML with units and
provenance (``jbeam config --show``, ``best.toml``): files that load back as the same beam.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from jbeam.config.build import Config
from jbeam.config.schema import DEFAULTS, SCHEMA, _rule, _toml_value

__all__ = ["config_to_dict", "show_config"]

#: keys computed from other keys where the file does not set them: the layout grid
#: (= [beam].length / [patches].length) and the cells the patch centres are on (labelled
#: "derived" here and in jbeam optimize's best.toml)
DERIVED_KEYS = frozenset({("patches", "layout_elements"), ("patches", "actuators"),
                          ("patches", "sensors")})


def _attr(config: Config, path: str):
    value = config
    for part in path.split("."):
        value = getattr(value, part)
    return value


def _plain(value):
    arr = np.asarray(value)
    if arr.dtype.kind in "iu" or isinstance(value, int):
        return arr.tolist()
    if arr.dtype.kind == "f":
        return arr.astype(float).tolist()
    return value


def _grid_cells(config: Config) -> tuple[int, list[int], list[int]] | None:
    """(n cells, actuator cells, sensor cells) if every patch is a cell of an equal grid."""
    L, lp = float(config.beam.length), float(config.patches.length)
    n = round(L / lp)
    if n < 1 or abs(n * lp - L) > 1e-9 * L:
        return None
    out = []
    for c in (config.patches.actuator_centres, config.patches.sensor_centres):
        k = np.ravel(np.asarray(c, dtype=float)) / lp + 0.5
        if np.any(np.abs(k - np.round(k)) > 1e-6):
            return None
        out.append([int(v) for v in np.round(k)])
    return n, out[0], out[1]


def config_to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """The effective value of every key that has one on ``config``, as plain Python.

    Patches are given in metres; ``actuators``/``sensors``/``layout_elements`` appear
    when every patch is a cell of an equal grid. ``[faces].poisson`` is omitted
    (``shear_modulus`` carries it).
    """
    out: dict[str, dict[str, Any]] = {s: {} for s in DEFAULTS}
    for (section, key), row in SCHEMA.items():
        if row.attr is not None:
            out[section][key] = _plain(_attr(config, row.attr))
    grid = _grid_cells(config)
    if grid is not None:
        out["patches"]["layout_elements"], out["patches"]["actuators"], \
            out["patches"]["sensors"] = grid
    return out


def show_config(config: Config, given: set[tuple[str, str]] = frozenset(), *,
                exact: bool = False,
                sources: Mapping[tuple[str, str], str] | None = None) -> str:
    """The effective configuration as TOML with units, that loads back as the same beam.

    Shorthand and derived keys that would contradict the metres are shown as comments.
    ``given`` marks the keys the user's file set (the rest are defaults). ``exact``
    writes every float to the last bit (a file that rebuilds a design bit for bit).
    ``sources`` (when given) is the provenance label of each ``(section, key)`` instead,
    ``"default"`` for a key it does not list.
    """
    eff = config_to_dict(config)
    lines = ["# the effective jbeam configuration: every key, its unit, and where it came "
             "from", "# (loads back with --config; commented keys are shown for reference)"]
    for section in DEFAULTS:
        lines.append(f"\n[{section}]")
        for key in DEFAULTS[section]:
            row = _rule(section, key)
            comment = key in ("poisson", "actuators", "sensors", "layout_elements")
            if key == "poisson" and key not in eff[section]:
                text = f"poisson = {_toml_value(config_poisson(config))}"
            elif key not in eff[section]:
                continue
            elif eff[section][key] is None:
                comment, text = True, f"{key} = ({row.derived})"
            else:
                text = f"{key} = {_toml_value(eff[section][key], exact)}"
            # the layout grid and the cell shorthand are computed from the metres unless
            # the file set them: "derived", as best.toml labels them too; so is a poisson
            # computed from E and G (the file gave shear_modulus, or G is not the default's)
            src = "from file" if (section, key) in given else (
                "derived" if row.default is None or (section, key) in DERIVED_KEYS
                or ((section, key) == POISSON and poisson_is_derived(config, given)) else
                "default")
            if sources is not None:
                src = sources.get((section, key), "default")
            unit = f"[{row.unit}] " if row.unit else ""
            lines.append(f"{'# ' if comment else ''}{text:<40} # {unit}{row.help} ({src})")
    return "\n".join(lines) + "\n"


POISSON = ("faces", "poisson")


def poisson_is_derived(config: Config, given=frozenset()) -> bool:
    """Whether the shown ``[faces].poisson`` is computed from E and G rather than the
    default: the file (``given``, ``(section, key)`` pairs) set ``shear_modulus``, or it set
    neither and the moduli imply another ratio than the default's (a Config built by hand).
    One rule for ``jbeam config --show`` and ``best.toml``."""
    if POISSON in given:
        return False
    if ("faces", "shear_modulus") in given:
        return True
    return config_poisson(config) != round(float(DEFAULTS["faces"]["poisson"]), 12)


def config_poisson(config: Config) -> float:
    """The faces' Poisson ratio E / (2 G) - 1 implied by the effective moduli."""
    m = config.beam.top_face.material
    return round(float(m.youngs_modulus) / (2.0 * float(m.shear_modulus)) - 1.0, 12)
