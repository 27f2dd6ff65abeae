"""The configuration's key table: one :class:`Key` row per ``[section].key`` - type,
unit, range, default, help - in :data:`SCHEMA`, the defaults (:data:`DEFAULTS`) and the
README's Markdown table (:func:`schema_markdown`). Parsing, validation, the dataclasses'
checks and ``jbeam config --show`` all read these rows; adding a key is one row.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax
import numpy as np

from jbeam.errors import ConfigError

__all__ = ["Key", "SCHEMA", "DEFAULTS", "schema_markdown"]


def _concrete(value) -> np.ndarray | None:
    """The value as a float array if it is concrete (not a tracer/placeholder), else None."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


@dataclasses.dataclass(frozen=True)
class Key:
    """One configuration key: a row of :data:`SCHEMA`.

    Attributes:
        section, key: ``[section].key`` in the TOML file.
        type: ``"float"``, ``"int"``, ``"str"``, ``"floats"`` or ``"ints"`` (lists).
        unit: SI unit ("" when dimensionless).
        range: allowed values, for every entry of a list: ``"> 0"``, ``">= 0"``,
            ``"(0, 1)"``, ``"[1, 4096]"``, ``"any"``, or choices ``"robust | parametric"``.
        default: the paper's value; ``None`` when derived (``derived`` says how).
        attr: where the effective value lives on a :class:`Config` (dotted path).
        help: one line for the README and ``jbeam config --show``.
        derived: how a ``None`` default is computed.
    """

    section: str
    key: str
    type: str
    unit: str
    range: str
    default: Any
    attr: str
    help: str
    derived: str = ""

    @property
    def name(self) -> str:
        return f"[{self.section}].{self.key}"

    @property
    def choices(self) -> tuple[str, ...] | None:
        return tuple(c.strip() for c in self.range.split("|")) if "|" in self.range else None

    def _in_range(self, x: float) -> bool:
        r = self.range.replace(" ", "")
        if r in ("any", "onthebeam"):
            return True
        m = re.fullmatch(rf"(>=|>)({_NUM})", r)
        if m:
            lo = float(m.group(2))
            return x >= lo if m.group(1) == ">=" else x > lo
        m = re.fullmatch(rf"([\[(])({_NUM}),({_NUM})([\])])", r)
        if m:
            lo, hi = float(m.group(2)), float(m.group(3))
            ok_lo = x >= lo if m.group(1) == "[" else x > lo
            ok_hi = x <= hi if m.group(4) == "]" else x < hi
            return ok_lo and ok_hi
        raise AssertionError(f"SCHEMA range {self.range!r} of {self.name} is not understood")

    def fail(self, value, why: str, name: str | None = None):
        shown = value.tolist() if isinstance(value, np.ndarray) else value
        unit = f" {self.unit}" if self.unit and not isinstance(shown, str) else ""
        raise ConfigError(f"{name or self.name}={shown!r}{unit}: {why}")

    @property
    def allowed(self) -> str:
        """The range as words: ``"in [1, 20000]"``, ``"> 0"``."""
        return f"in {self.range}" if self.range[0] in "[(" else self.range

    def check(self, value, name: str | None = None) -> None:
        """Raise :class:`ConfigError` unless ``value`` has this key's type and range.

        Tracers pass unchecked (they are validated where they were concrete).
        """
        if self.choices is not None:
            if value not in self.choices:
                self.fail(value, f"must be one of {' | '.join(map(repr, self.choices))}",
                          name)
            return
        each = "every entry must be" if self.type in ("floats", "ints") else "must be"
        if self.type in ("int", "ints"):
            entries = [value] if self.type == "int" else list(np.ravel(value))
            for e in entries:
                if isinstance(e, bool) or not isinstance(e, (int, np.integer)) \
                        or not self._in_range(int(e)):
                    self.fail(value, f"{each} an integer {self.allowed}", name)
            return
        if isinstance(value, str):
            self.fail(value, f"{each} a number", name)
        arr = _concrete(value)
        if arr is None:
            return
        if self.type == "float" and arr.ndim != 0:
            self.fail(arr, "must be a single number", name)
        if not np.all(np.isfinite(arr)):
            self.fail(arr if arr.ndim else float(arr), f"{each} finite", name)
        if any(not self._in_range(float(x)) for x in np.ravel(arr)):
            self.fail(arr if arr.ndim else float(arr), f"{each} {self.allowed}", name)

    def parse(self, value):
        """A TOML value checked for type and range, as the Python type of this key."""
        if self.type == "str":
            if not isinstance(value, str):
                self.fail(value, "must be a string")
        elif self.type == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(value, f"must be an integer {self.allowed}")
        elif self.type == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(value, "must be a number")
            value = float(value)
        else:
            if not isinstance(value, list):
                self.fail(value, "must be a list")
            if self.type == "floats":
                for v in value:
                    if isinstance(v, bool) or not isinstance(v, (int, float)):
                        self.fail(value, f"must be a list of numbers (entry {v!r} is not)")
                value = [float(v) for v in value]
            else:
                for v in value:
                    if isinstance(v, bool) or not isinstance(v, int):
                        self.fail(value, f"must be a list of integers (entry {v!r} is not)")
        self.check(value)
        return value


_ROWS: list[tuple] = [
    # section, key, type, unit, range, default, attribute on Config, help[, derived default]
    ("beam", "length", "float", "m", "> 0", 0.20, "beam.length", "length L, clamp to free tip"),
    ("beam", "width", "float", "m", "> 0", 0.02, "beam.width", "width c"),
    ("beam", "n_elements", "int", "", "[1, 20000]", 8, "beam.n_elements",
     "equal FE elements; numerical only - patches never move with it (size limits: "
     "README)"),
    ("beam", "shear_correction", "float", "", "(0, 1]", 5.0 / 6.0, "beam.shear_correction",
     "shear correction factor kappa"),
    ("faces", "thickness", "float", "m", "> 0", 1.0e-3, "beam.top_face.thickness",
     "each face layer (top and bottom identical)"),
    ("faces", "youngs_modulus", "float", "Pa", "> 0", 193.06e9,
     "beam.top_face.material.youngs_modulus", "face Young's modulus E"),
    ("faces", "poisson", "float", "", "(-1, 0.5)", 0.3, None,
     "face Poisson ratio; gives shear_modulus = E / (2 (1 + poisson)); not with "
     "shear_modulus"),
    ("faces", "shear_modulus", "float", "Pa", "> 0", None,
     "beam.top_face.material.shear_modulus", "face shear modulus G; not with poisson",
     "E / (2 (1 + poisson))"),
    ("faces", "density", "float", "kg/m^3", "> 0", 8030.0, "beam.top_face.material.density",
     "face density"),
    ("piezo", "thickness", "float", "m", "> 0", 1.0e-3, "beam.core_thickness",
     "piezo thickness = core thickness"),
    ("piezo", "youngs_modulus", "float", "Pa", "> 0", 84.1e9, "beam.piezo.youngs_modulus",
     "piezo Young's modulus E_p"),
    ("piezo", "shear_modulus", "float", "Pa", "> 0", 23.0e9, "beam.piezo.shear_modulus",
     "piezo shear modulus G_p = 1/s55"),
    ("piezo", "density", "float", "kg/m^3", "> 0", 7900.0, "beam.piezo.density",
     "piezo density"),
    ("piezo", "d15", "float", "m/V", "any", 741e-12, "beam.piezo.d15",
     "shear piezoelectric strain constant (e15 = d15 G_p)"),
    ("foam", "youngs_modulus", "float", "Pa", ">= 0", 0.0, "beam.foam.youngs_modulus",
     "core material away from the patches"),
    ("foam", "shear_modulus", "float", "Pa", ">= 0", 0.0, "beam.foam.shear_modulus",
     "foam shear modulus"),
    ("foam", "density", "float", "kg/m^3", ">= 0", 0.0, "beam.foam.density", "foam density"),
    ("patches", "actuator_centres", "floats", "m", "on the beam", None, "patches.actuator_centres",
     "actuator patch centres from the clamp; not with actuators", "from actuators"),
    ("patches", "sensor_centres", "floats", "m", "on the beam", None, "patches.sensor_centres",
     "sensor patch centres from the clamp; not with sensors", "from sensors"),
    ("patches", "length", "float", "m", "> 0", None, "patches.length",
     "length of every patch", "[beam].length / [patches].layout_elements"),
    ("patches", "actuators", "ints", "", ">= 1", [2, 4], None,
     "shorthand: actuator cells 1..layout_elements of the layout grid, from the clamp"),
    ("patches", "sensors", "ints", "", ">= 1", [6, 8], None,
     "shorthand: sensor cells of the layout grid"),
    ("patches", "layout_elements", "int", "", "[1, 20000]", 8, None,
     "cells of the layout grid that actuators/sensors number (the paper's mesh); not "
     "[beam].n_elements"),
    ("electronics", "signal_gain", "float", "V/A", "> 0", 100.0, "signal_gain",
     "sensor signal-conditioner gain Gc (y = Gc dq/dt)"),
    ("electronics", "amplifier", "str", "", "current | charge", "charge", "sensor_amplifier",
     "sensor amplifier: current (the paper's: y = Gc dq/dt, strain rate) or charge "
     "(y = Gq q, strain)"),
    ("electronics", "charge_gain", "float", "V/C", "> 0", 1.0e9, "charge_gain",
     "charge-amplifier gain Gq (used with amplifier = \"charge\"; 1e9 V/C = 1 mV/pC)"),
    ("damping", "alpha", "float", "1/s", ">= 0", 1.0e-3, "rayleigh_alpha",
     "Rayleigh alpha of C* = alpha M* + beta K*"),
    ("damping", "beta", "float", "s", ">= 0", 1.0e-4, "rayleigh_beta", "Rayleigh beta"),
    ("model", "n_modes", "int", "", "[1, 200]", 3, "n_modes",
     "retained bending modes (at most 3 [beam].n_elements)"),
    ("control", "tau", "float", "s", "> 0", 0.004, "control.tau", "output-sampling interval"),
    ("control", "N", "int", "", "[1, 10000]", 10, "control.N",
     "sub-intervals of tau (Delta = tau / N); size limits: README"),
    ("control", "target_damping", "floats", "", "(0, 1)", None, "control.target_damping",
     "injection-pole damping ratio, one per retained mode", "0.05 per mode"),
    ("control", "frequency_ratio", "floats", "", "> 0", None, "control.frequency_ratio",
     "injection-pole frequency / open-loop frequency, one per retained mode",
     "1 per mode"),
    ("control", "injection", "str", "", "robust | parametric", "robust", "control.injection",
     "route to G: place_poles or parametric eigenstructure assignment"),
    ("control", "gain", "str", "", "optimal | lmi", "optimal", "control.gain",
     "the deployed K: optimal (optimized directly on the design cost from K = 0 and "
     "from the LMI gain, the better kept) or lmi (the paper's LMI gain; jbeam optimize "
     "then trains the injection poles through the parametric G and solves the LMI at "
     "its answers)"),
    ("control", "refine_steps", "int", "", "[0, 100000]", 0, "control.refine_steps",
     "gradient steps refining the LMI gain K on the design loss (0 = the paper)"),
    ("control", "tip_reference", "float", "m^2 s", "> 0", None, "control.tip_reference",
     "tip-energy reference J_ref of the design loss (jbeam optimize writes its own)",
     "the open-loop tip energy of this configuration"),
    ("control", "designed_modes", "ints", "", ">= 1", None, "control.designed_modes",
     "1-based retained modes whose poles K moves; the rest are designed around",
     "every coupled mode that is not fast-decaying"),
    ("disturbance", "impulse", "float", "N s", "> 0", 1.0e-4, "disturbance_impulse",
     "transverse tip impulse of every command (small-deflection range)"),
    ("disturbance", "timing", "str", "", "any | sample", "any", "disturbance_timing",
     "when the tap lands: any instant of the output period (the phase-averaged cost, "
     "voltage for the worst arrival time) or exactly on a sample (the paper's)"),
    ("disturbance", "duration", "float", "s", ">= 0", 5.0e-4, "disturbance_duration",
     "duration of the tap, a half sine of the same impulse (an impact hammer's; 0 = an "
     "ideal impulse)"),
    ("actuators", "voltage_limit", "float", "V", "> 0", 200.0, "voltage_limit",
     "peak actuator drive voltage"),
    # [robust]: the beam as built (SPEC §16), a fixed seeded family of members; every
    # spread is relative: a member's value is nominal x (1 + spread x z), z in [-1, 1]
    ("robust", "face_modulus", "float", "", "[0, 1)", 0.0, "robust.face_modulus",
     "relative spread of the faces' Young's and shear moduli (scaled together; 0 = off)"),
    ("robust", "face_density", "float", "", "[0, 1)", 0.0, "robust.face_density",
     "relative spread of the face density (0 = off)"),
    ("robust", "piezo_density", "float", "", "[0, 1)", 0.0, "robust.piezo_density",
     "relative spread of the piezo density (0 = off)"),
    ("robust", "face_thickness", "float", "", "[0, 1)", 0.0, "robust.face_thickness",
     "relative spread of the face thickness (both faces together; 0 = off)"),
    ("robust", "piezo_thickness", "float", "", "[0, 1)", 0.0, "robust.piezo_thickness",
     "relative spread of the piezo (core) thickness (0 = off)"),
    ("robust", "d15", "float", "", "[0, 1)", 0.0, "robust.d15",
     "relative spread of d15 (actuator and sensor together; 0 = off)"),
    ("robust", "alpha", "float", "", "[0, 1]", 0.0, "robust.alpha",
     "relative spread of the Rayleigh alpha (0 = off)"),
    ("robust", "beta", "float", "", "[0, 1]", 0.0, "robust.beta",
     "relative spread of the Rayleigh beta (0 = off)"),
    ("robust", "members", "int", "", "[3, 1024]", 16, "robust.members",
     "members of the family: the nominal beam + a seeded Latin hypercube whose levels "
     "span every spread end to end (used when a spread is > 0)"),
    ("robust", "seed", "int", "", "[0, 2147483647]", 0, "robust.seed",
     "seed of the family's Latin hypercube pairing (a fixed family per seed)"),
    ("robust", "aggregate", "str", "", "mean | worst", "mean", "robust.aggregate",
     "the family's design cost: the mean over its members or the worst member"),
]
#: Every configuration key, by ``(section, key)``, in file order.
SCHEMA: dict[tuple[str, str], Key] = {(r[0], r[1]): Key(*r) for r in _ROWS}
#: Every TOML key with its default (the paper's value, SPEC §13). ``None`` = derived.
DEFAULTS: dict[str, dict[str, Any]] = {}
for _k in SCHEMA.values():
    DEFAULTS.setdefault(_k.section, {})[_k.key] = _k.default


def _rule(section: str, key: str) -> Key:
    return SCHEMA[(section, key)]


def _toml_value(value, exact: bool = False) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v, exact) for v in value) + "]"
    if isinstance(value, float):
        short = float(f"{value:.15g}")      # 0.037500000000000006 -> 0.0375 (1 ulp)
        if not exact:
            value = short if abs(short - value) <= 2 * np.spacing(abs(value)) else value
        if value != 0 and not 1e-3 <= abs(value) < 1e6:
            return np.format_float_scientific(value, unique=True, trim="-").replace("+", "")
        return repr(value)
    return str(value)


def schema_markdown() -> str:
    """The README's key list: a Markdown table generated from :data:`SCHEMA`."""
    rows = ["| key | type | unit | range | default | meaning |", "|---|---|---|---|---|---|"]
    for row in SCHEMA.values():
        default = row.derived if row.default is None else _toml_value(row.default)
        rows.append(f"| `{row.name}` | {row.type} | {row.unit or '-'} | "
                    f"{row.range.replace('|', 'or')} | {default} | {row.help} |")
    return "\n".join(rows) + "\n"
