"""TOML to :class:`~jbeam.config.build.Config`: reading the file (every file-system and
decoding problem one line naming it), checking each key against its schema row, keys that
contradict each other, unit slips (:mod:`jbeam.config.plausibility`) and the patch layout, and
building the dataclasses (SPEC §13, §14).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jbeam.config.build import (
    ROBUST_SPREADS,
    Beam,
    Config,
    Control,
    Layer,
    Material,
    Patches,
    PiezoMaterial,
    Robust,
    element_centres,
)
from jbeam.config.geometry import check_patch_layout
from jbeam.config.plausibility import check_plausible
from jbeam.config.schema import DEFAULTS, SCHEMA, _rule
from jbeam.errors import ConfigError

__all__ = ["config_from_dict", "read_config_file", "load_config"]


#: Keys that say the same thing; giving both is refused (one would be silently ignored).
_EXCLUSIVE = [(("faces", "poisson"), ("faces", "shear_modulus")),
              (("patches", "actuators"), ("patches", "actuator_centres")),
              (("patches", "sensors"), ("patches", "sensor_centres"))]


def _parse(data: Mapping[str, Mapping[str, Any]]) -> tuple[dict, set]:
    """(every key's value, defaults filled in; the keys the file gave)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"a configuration is a table of sections, got {type(data).__name__}")
    merged: dict[str, dict[str, Any]] = {s: dict(v) for s, v in DEFAULTS.items()}
    given: set[tuple[str, str]] = set()
    for section, table in data.items():
        if section not in DEFAULTS:
            raise ConfigError(f"unknown section [{section}]; allowed: "
                              f"{', '.join(f'[{s}]' for s in DEFAULTS)}")
        if not isinstance(table, Mapping):
            raise ConfigError(f"[{section}] must be a table of keys, got {table!r}")
        for key, value in table.items():
            if (section, key) not in SCHEMA:
                raise ConfigError(f"unknown key [{section}].{key}; allowed in [{section}]: "
                                  f"{', '.join(DEFAULTS[section])}")
            merged[section][key] = _rule(section, key).parse(value)
            given.add((section, key))
    for a, b in _EXCLUSIVE:
        if a in given and b in given:
            raise ConfigError(
                f"[{a[0]}].{a[1]}={merged[a[0]][a[1]]!r} and [{b[0]}].{b[1]}="
                f"{merged[b[0]][b[1]]!r} both given: they describe the same thing; give one")
    in_cells = [short for short, long in (("actuators", "actuator_centres"),
                                          ("sensors", "sensor_centres"))
                if ("patches", long) not in given]
    if ("patches", "layout_elements") in given and not in_cells:
        raise ConfigError(
            f"[patches].layout_elements={merged['patches']['layout_elements']} has no effect: "
            "every patch is given in metres (it numbers the cells of actuators/sensors)")
    return merged, given


def config_from_dict(data: Mapping[str, Mapping[str, Any]]) -> Config:
    """Build a :class:`Config` from a parsed TOML mapping (SPEC §13, §14).

    Missing keys take the paper's values; unknown sections or keys, wrong types,
    out-of-range values, keys that contradict each other and patch layouts that overlap,
    overhang or reach past the clamp raise :class:`ConfigError` naming ``[section].key``.
    """
    merged, given = _parse(data)
    check_plausible(merged)                # unit slips (jbeam.config.plausibility)
    b, f, pz, fo = merged["beam"], merged["faces"], merged["piezo"], merged["foam"]
    face = (Material(f["youngs_modulus"], f["shear_modulus"], f["density"])
            if f["shear_modulus"] is not None
            else Material.isotropic(f["youngs_modulus"], f["poisson"], f["density"]))
    beam = Beam(
        length=b["length"], width=b["width"],
        bottom_face=Layer(f["thickness"], face), top_face=Layer(f["thickness"], face),
        core_thickness=pz["thickness"],
        piezo=PiezoMaterial(pz["youngs_modulus"], pz["shear_modulus"], pz["density"],
                            pz["d15"]),
        foam=Material(fo["youngs_modulus"], fo["shear_modulus"], fo["density"]),
        shear_correction=b["shear_correction"], n_elements=b["n_elements"])

    p = merged["patches"]
    cells = p["layout_elements"]
    centres = {}
    for kind, short in (("actuator", "actuators"), ("sensor", "sensors")):
        if p[f"{kind}_centres"] is not None:
            centres[kind] = np.asarray(p[f"{kind}_centres"], dtype=float)
            continue
        for e in p[short]:
            if e > cells:
                raise ConfigError(
                    f"[patches].{short}={p[short]}: entry {e} must be in 1..{cells} (cells "
                    f"of the {cells}-cell layout grid [patches].layout_elements, numbered "
                    "from the clamp)")
        centres[kind] = element_centres(beam, p[short], n_cells=cells)
    length = p["length"] if p["length"] is not None else b["length"] / cells
    try:
        check_patch_layout(b["length"], centres["actuator"], centres["sensor"], length)
    except ConfigError as exc:
        raise ConfigError(f"[patches]: {exc}") from None
    patches = Patches(centres["actuator"], centres["sensor"], length)

    n_modes = merged["model"]["n_modes"]
    c = dict(merged["control"])
    if c["target_damping"] is None:
        c["target_damping"] = [0.05] * n_modes
    for key in ("target_damping", "frequency_ratio"):
        if c[key] is not None:
            if len(c[key]) != n_modes:
                raise ConfigError(f"[control].{key} has {len(c[key])} entries; needs one per "
                                  f"retained mode ([model].n_modes={n_modes})")
            c[key] = np.asarray(c[key], dtype=float)
    if c["designed_modes"] is not None:
        c["designed_modes"] = tuple(sorted(c["designed_modes"]))
    control = Control(**c)
    timing, duration = merged["disturbance"]["timing"], float(merged["disturbance"]["duration"])
    if timing == "sample" and duration > float(control.tau):
        raise ConfigError(
            f"[disturbance].duration = {duration:g} s with timing = \"sample\" and "
            f"[control].tau = {float(control.tau):g} s: a tap longer than tau has samples "
            "inside it, which the synchronised model (the tap ending on a sample, the loop "
            "acting from it) does not cover; use timing = \"any\" (the tap followed "
            "through the loop, SPEC 17) or a duration <= tau")
    return Config(
        beam=beam, patches=patches, signal_gain=merged["electronics"]["signal_gain"],
        rayleigh_alpha=merged["damping"]["alpha"], rayleigh_beta=merged["damping"]["beta"],
        control=control, disturbance_impulse=merged["disturbance"]["impulse"],
        voltage_limit=merged["actuators"]["voltage_limit"], n_modes=n_modes,
        disturbance_timing=merged["disturbance"]["timing"],
        disturbance_duration=float(merged["disturbance"]["duration"]),
        sensor_amplifier=merged["electronics"]["amplifier"],
        charge_gain=float(merged["electronics"]["charge_gain"]),
        robust=_robust_from(merged["robust"], given))


def _robust_from(values: Mapping[str, Any], given: set[tuple[str, str]]) -> Robust:
    """The ``[robust]`` settings; a family key set away from its default while every
    spread is 0 is refused (it would be silently ignored)."""
    robust = Robust(**{k: (float(v) if k in ROBUST_SPREADS else v)
                       for k, v in values.items()})
    if not robust.enabled:
        for key in ("members", "seed", "aggregate"):
            if ("robust", key) in given and values[key] != _rule("robust", key).default:
                raise ConfigError(
                    f"[robust].{key}={values[key]!r} has no effect: every [robust] spread "
                    f"is 0 (the family is off); set a spread, e.g. [robust].face_modulus "
                    f"= 0.1, or drop the key")
    return robust


def read_config_file(path: str | Path) -> dict:
    """The parsed TOML mapping of ``path``; every file-system or decoding problem is a
    one-line :class:`ConfigError` naming the file."""
    path = Path(path)
    name = str(path)
    limit = 1_000_000
    try:
        if path.exists() and not path.is_dir() and not path.is_file():
            raise ConfigError(f"config file {name!r} is not a regular file (a device, pipe "
                              "or socket)")
        with path.open("rb") as fh:
            raw = fh.read(limit + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file {name!r} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {name!r} is a directory, not a TOML file") from None
    except PermissionError:
        raise ConfigError(f"config file {name!r} cannot be read (permission denied)") from None
    except OSError as exc:
        raise ConfigError(f"config file {name!r} cannot be read: {exc.strerror or exc}") \
            from None
    if len(raw) > limit:
        raise ConfigError(f"config file {name!r} is larger than 1 MB; a configuration is a "
                          "small TOML text file")
    for bom, enc in ((b"\xff\xfe", "UTF-16 (little-endian)"), (b"\xfe\xff",
                                                               "UTF-16 (big-endian)")):
        if raw.startswith(bom):
            raise ConfigError(f"config file {name!r} is {enc} text (it starts with the "
                              f"byte-order mark {bom.hex(' ').upper()}): save it as UTF-8 "
                              "(a UTF-8 byte-order mark is accepted)")
    try:
        text = raw.decode("utf-8-sig")     # a UTF-8 byte-order mark is dropped
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {name!r} is not UTF-8 text (byte {exc.start}): "
                          "a configuration is a TOML text file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {name!r} is not valid TOML: {exc}") from None


def load_config(path: str | Path) -> Config:
    """Read a TOML configuration file (SPEC §13); an empty file is the paper's beam.

    Raises:
        ConfigError: missing/unreadable/binary file, TOML syntax error, unknown key, bad
        value, contradicting keys, a bad patch layout.
    """
    return config_from_dict(read_config_file(path))
