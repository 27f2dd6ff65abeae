"""Configuration: one schema, and frozen dataclass pytrees for the beam, patches, controller.

:data:`SCHEMA` is the single table of every configuration key - section, key, type,
unit, range, default, help - and drives TOML parsing, validation (the dataclasses check
their fields against the same rows), the defaults, ``jbeam config --show`` and the
README's key list (``jbeam config --keys``). Adding a key is one row; a ``[control]``
row whose key is a :class:`Control` field needs nothing else.

Physical numbers are array leaves (traceable, differentiable, vmappable); integers that
set array shapes (``n_elements``, ``n_modes``, ``N``) and model options are static
fields. Validation runs in ``__post_init__`` on concrete values only, so JAX can rebuild
these objects with tracers inside ``jit``/``vmap``/``grad``.

Patches are physical: centres in m from the clamp and a length in m
(``[patches] actuator_centres``, ``sensor_centres``, ``length``). Element numbers
(``[patches] actuators``, ``sensors``) are the paper's shorthand: they number the cells
of a *layout grid* of ``[patches] layout_elements`` equal cells (8, the paper's mesh, by
default), not the FE mesh, and are converted to metres once. ``[beam] n_elements`` is
a numerical choice only: refining the mesh never moves or shrinks a patch. The
geometry of a layout (overlaps, overhangs, the clamp) is checked in one place,
:func:`check_patch_layout`.

Units are SI throughout: m, Pa, kg/m^3, m/V, s.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jbeam.errors import ConfigError
from jbeam.plausibility import check_plausible
from jbeam.pytree import pytree_dataclass, static_field

__all__ = [
    "Material",
    "PiezoMaterial",
    "Layer",
    "Beam",
    "Patches",
    "Control",
    "Robust",
    "ROBUST_SPREADS",
    "Config",
    "Key",
    "SCHEMA",
    "DEFAULTS",
    "paper_config",
    "default_config",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "read_config_file",
    "element_centres",
    "check_patch_layout",
    "schema_markdown",
    "show_config",
]


# --- the schema --------------------------------------------------------------------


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
     "from the LMI gain, the better kept) or lmi (the paper's LMI gain)"),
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


# --- geometry ----------------------------------------------------------------------

_GEOMETRY_TOL = 1e-9  # m: patches touching edge to edge do not overlap


def check_patch_layout(beam_length, actuator_centres, sensor_centres, length, *,
                       overlap: bool = True) -> None:
    """The one place patch geometry is checked (SPEC §12, issue 12).

    Every patch ``[x - l_p/2, x + l_p/2]`` must lie on the beam ``[0, L]`` (not past
    the clamp, not past the free end) and, with ``overlap=True``, no two patches -
    actuators with sensors too - may overlap (touching edges are allowed). Tracers are
    not checked. The optimizer's relaxed layouts, which may overlap while it moves
    them, use ``overlap=False`` and the separate overlap penalty of the loss.

    Args:
        beam_length: L [m].
        actuator_centres, sensor_centres: (m,), (p,) centres [m] from the clamp.
        length: patch length l_p [m].
        overlap: also refuse overlapping patches.

    Raises:
        ConfigError: naming the patches, their centres and the overlap or overhang in mm.
    """
    L, lp = _concrete(beam_length), _concrete(length)
    act, sen = _concrete(actuator_centres), _concrete(sensor_centres)
    if L is None or lp is None or act is None or sen is None:
        return
    L, lp = float(L), float(lp)
    patches = [(f"actuator {i + 1}", float(x)) for i, x in enumerate(np.ravel(act))] + \
              [(f"sensor {i + 1}", float(x)) for i, x in enumerate(np.ravel(sen))]
    mm = lambda v: f"{v * 1e3:.3g} mm"
    if lp > L + _GEOMETRY_TOL:
        raise ConfigError(
            f"the patch length {lp:.6g} m is longer than the beam ({L:.6g} m): no patch fits "
            "on it - shorten [patches].length (default: one layout cell, [beam].length / "
            "[patches].layout_elements) or lengthen [beam].length")
    if overlap and len(patches) * lp > L + _GEOMETRY_TOL:
        raise ConfigError(
            f"{len(patches)} patches of {mm(lp)} need {len(patches) * lp:.6g} m side by "
            f"side, more than the {L:.6g} m beam: shorten [patches].length to at most "
            f"{L / len(patches):.6g} m or use fewer patches")
    for name, x in patches:
        if not math.isfinite(x):
            raise ConfigError(f"{name} centre x={x} m: must be finite")
        if x - lp / 2 < -_GEOMETRY_TOL:
            raise ConfigError(
                f"{name} at x={x:.6g} m extends {mm(lp / 2 - x)} past the clamp (x < 0; "
                f"patch length {mm(lp)}): centres must lie in [{lp / 2:.6g}, "
                f"{L - lp / 2:.6g}] m")
        if x + lp / 2 > L + _GEOMETRY_TOL:
            raise ConfigError(
                f"{name} at x={x:.6g} m overhangs the free end by {mm(x + lp / 2 - L)} "
                f"(beam length {L:.6g} m, patch length {mm(lp)}): centres must lie in "
                f"[{lp / 2:.6g}, {L - lp / 2:.6g}] m")
    if not overlap:
        return
    for i, (a, xa) in enumerate(patches):
        for b, xb in patches[i + 1:]:
            common = lp - abs(xa - xb)
            if common > _GEOMETRY_TOL:
                raise ConfigError(
                    f"{a} (x={xa:.6g} m) and {b} (x={xb:.6g} m) overlap by {mm(common)} "
                    f"(patch length {mm(lp)}); a core holds one patch at a place - move "
                    f"them at least {mm(lp)} apart")


# --- the data types ----------------------------------------------------------------


@pytree_dataclass
class Material:
    """An isotropic elastic material.

    Attributes:
        youngs_modulus: E [Pa], >= 0 (0 for the paper's massless foam).
        shear_modulus: G [Pa], >= 0.
        density: rho [kg/m^3], >= 0.
    """

    youngs_modulus: Any
    shear_modulus: Any
    density: Any

    def __post_init__(self):
        for key in ("youngs_modulus", "shear_modulus", "density"):
            _rule("foam", key).check(getattr(self, key), f"Material.{key}")

    @classmethod
    def isotropic(cls, youngs_modulus, poisson, density) -> Material:
        """Material with ``G = E / (2 (1 + poisson))``."""
        _rule("faces", "poisson").check(poisson)
        return cls(youngs_modulus, youngs_modulus / (2.0 * (1.0 + poisson)), density)


@pytree_dataclass
class PiezoMaterial:
    """The shear-mode piezoceramic core material (poled along x).

    Attributes:
        youngs_modulus: E_p [Pa] > 0.
        shear_modulus: G_p = 1/s55 [Pa] > 0.
        density: rho_p [kg/m^3] > 0.
        d15: shear piezoelectric strain constant [m/V]; ``e15 = d15 G_p`` [C/m^2].
    """

    youngs_modulus: Any
    shear_modulus: Any
    density: Any
    d15: Any

    def __post_init__(self):
        for key in ("youngs_modulus", "shear_modulus", "density", "d15"):
            _rule("piezo", key).check(getattr(self, key))

    @property
    def e15(self):
        """Piezoelectric stress constant e15 = d15 G_p [C/m^2]."""
        return self.d15 * self.shear_modulus

    @property
    def elastic(self) -> Material:
        return Material(self.youngs_modulus, self.shear_modulus, self.density)


@pytree_dataclass
class Layer:
    """One layer of the stack: a thickness [m] > 0 and its material."""

    thickness: Any
    material: Material

    def __post_init__(self):
        _rule("faces", "thickness").check(self.thickness, "layer thickness")


@pytree_dataclass
class Beam:
    """A clamped-free sandwich beam: bottom face / core / top face.

    The core is the piezo material where a patch covers it and foam elsewhere; its
    thickness is the piezo thickness. Elements are numbered 1..n_elements from the clamp.

    Attributes:
        length: L [m] > 0.
        width: c [m] > 0.
        bottom_face, top_face: face layers (different faces give B11 != 0).
        core_thickness: t_c [m] > 0.
        piezo: core material under a patch.
        foam: core material elsewhere.
        shear_correction: kappa (5/6 by default), in (0, 1].
        n_elements: number of equal elements (static), >= 1.
    """

    length: Any
    width: Any
    bottom_face: Layer
    top_face: Layer
    core_thickness: Any
    piezo: PiezoMaterial
    foam: Material
    shear_correction: Any = 5.0 / 6.0
    n_elements: int = static_field(default=8)

    def __post_init__(self):
        for key in ("length", "width", "shear_correction", "n_elements"):
            _rule("beam", key).check(getattr(self, key))
        _rule("piezo", "thickness").check(self.core_thickness)
        for side, layer in (("bottom", self.bottom_face), ("top", self.top_face)):
            for key in ("youngs_modulus", "shear_modulus", "density"):
                _rule("faces", key).check(getattr(layer.material, key),
                                          f"[faces].{key} ({side} face)")

    @property
    def element_length(self):
        """l = L / n_elements [m]."""
        return self.length / self.n_elements


def element_centres(beam: Beam, elements: Sequence[int], *,
                    n_cells: int | None = None) -> np.ndarray:
    """Mid-points [m] of 1-based cells ``elements`` of ``n_cells`` equal cells of the beam.

    ``n_cells`` defaults to the beam's FE mesh (``beam.n_elements``).
    """
    n = beam.n_elements if n_cells is None else n_cells
    elements = list(elements)
    for e in elements:
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or not 1 <= e <= n:
            raise ConfigError(
                f"patch element {e!r}: must be an integer in 1..{n} (cells of a {n}-cell "
                "grid, numbered from the clamp)")
    return (np.asarray(elements, dtype=float) - 0.5) * (float(beam.length) / n)


@pytree_dataclass
class Patches:
    """Piezo patches: continuous centres; a discrete element layout is the special case.

    Attributes:
        actuator_centres: (m,) actuator patch centres x_j [m].
        sensor_centres: (p,) sensor patch centres [m].
        length: patch length l_p [m] > 0 (the element length for a discrete layout).
        smoothing: width sigma [m] of the Gaussian that smooths the patch edges in the
            relaxed coverage (static; 0 = exact overlap, see
            :func:`jbeam.model.assembly.patch_coverage`).
    """

    actuator_centres: Any
    sensor_centres: Any
    length: Any
    smoothing: float = static_field(default=0.0)

    def __post_init__(self):
        _rule("patches", "length").check(self.length)
        _rule("patches", "actuator_centres").check(self.actuator_centres)
        _rule("patches", "sensor_centres").check(self.sensor_centres)
        if not (isinstance(self.smoothing, (int, float)) and self.smoothing >= 0
                and math.isfinite(self.smoothing)):
            raise ConfigError(f"patches.smoothing={self.smoothing!r}: must be a float >= 0 m")

    @classmethod
    def from_elements(cls, beam: Beam, actuators: Sequence[int], sensors: Sequence[int],
                      length=None, smoothing: float = 0.0, *,
                      n_cells: int | None = None) -> Patches:
        """Discrete layout: one patch centred on each listed (1-based) cell.

        The cells are those of a grid of ``n_cells`` equal cells (default: the beam's FE
        mesh); ``length`` defaults to the cell length.

        Raises:
            ConfigError: a cell number out of range, or patches that overlap.
        """
        n = beam.n_elements if n_cells is None else n_cells
        length = float(beam.length) / n if length is None else length
        act = element_centres(beam, actuators, n_cells=n)
        sen = element_centres(beam, sensors, n_cells=n)
        check_patch_layout(beam.length, act, sen, length)
        return cls(act, sen, length, smoothing)

    @property
    def n_actuators(self) -> int:
        return int(np.shape(self.actuator_centres)[-1]) if np.ndim(self.actuator_centres) else 0

    @property
    def n_sensors(self) -> int:
        return int(np.shape(self.sensor_centres)[-1]) if np.ndim(self.sensor_centres) else 0


@pytree_dataclass
class Control:
    """Periodic-output-feedback settings (the ``[control]`` section, key = field name).

    Attributes:
        tau: output-sampling interval tau [s] > 0.
        target_damping: (r,) damping ratio targets zeta_i in (0, 1) of the injection poles.
        frequency_ratio: (r,) natural frequency of each injection pole over the mode's
            open-loop frequency (> 0; 1 keeps it). None = all ones.
        N: number of sub-intervals of tau (static), >= 1; Delta = tau / N.
        injection: route to G (static): ``"robust"`` (``place_poles``) or
            ``"parametric"`` (eigenstructure assignment with the default free vectors).
        gain: the deployed K (static): ``"optimal"`` - optimized directly on the design
            cost (:mod:`jbeam.design.gains`) from K = 0 and from the LMI gain, the better kept -
            or ``"lmi"``, the paper's LMI gain (refined if ``refine_steps > 0``).
        refine_steps: gradient steps of LQ-optimal refinement of the LMI gain K on the
            design loss (static; 0 = the paper's method, K from the LMI alone).
        designed_modes: 1-based retained modes whose poles the controller moves (static
            tuple); None = every coupled, underdamped mode that does not decay by 1e-3
            within tau (see :func:`jbeam.control.pof_design.designed_modes`); the others keep their
            open-loop poles and the design is done around them.
    """

    tau: Any
    target_damping: Any
    frequency_ratio: Any = None
    N: int = static_field(default=10)
    injection: str = static_field(default="robust")
    gain: str = static_field(default="optimal")
    refine_steps: int = static_field(default=0)
    designed_modes: tuple[int, ...] | None = static_field(default=None)
    tip_reference: Any = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if ("control", f.name) in SCHEMA and value is not None:
                _rule("control", f.name).check(value)
        dm = self.designed_modes
        if dm is not None and (len(set(dm)) != len(dm) or not dm):
            raise ConfigError(f"[control].designed_modes={list(dm)!r}: must be distinct "
                              "1-based mode numbers (at least one)")


#: The spread keys of ``[robust]``, in the order of the family's perturbation axes.
ROBUST_SPREADS = ("face_modulus", "face_density", "piezo_density", "face_thickness",
                  "piezo_thickness", "d15", "alpha", "beta")


@dataclasses.dataclass(frozen=True)
class Robust:
    """The ``[robust]`` section: the beam as built, a fixed seeded family of models.

    Every spread is relative and dimensionless: a member has ``nominal x (1 + s z)`` with
    ``z`` in [-1, 1]. All spreads 0 (the default) is off: the nominal beam alone. The
    members are chosen by :func:`jbeam.design.robust.family_offsets` (the nominal, then a
    seeded Latin hypercube whose levels span [-1, 1] end to end). Plain (hashable) settings:
    a static field of :class:`Config`.

    Attributes:
        face_modulus: spread of the faces' E and G (scaled together, Poisson kept).
        face_density, piezo_density: spreads of the densities.
        face_thickness: spread of the face thickness (both faces by the same factor).
        piezo_thickness: spread of the piezo (core) thickness.
        d15: spread of the shear piezoelectric constant (actuators and sensors alike).
        alpha, beta: spreads of the Rayleigh coefficients.
        members: members of the family, the nominal included, in [3, 1024].
        seed: seed of the Latin hypercube's pairing, >= 0.
        aggregate: ``"mean"`` (the cost averaged over the members) or ``"worst"``.
    """

    face_modulus: float = 0.0
    face_density: float = 0.0
    piezo_density: float = 0.0
    face_thickness: float = 0.0
    piezo_thickness: float = 0.0
    d15: float = 0.0
    alpha: float = 0.0
    beta: float = 0.0
    members: int = 16
    seed: int = 0
    aggregate: str = "mean"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _rule("robust", f.name).check(getattr(self, f.name))

    @property
    def spreads(self) -> dict[str, float]:
        """``{key: spread}`` of every spread key, in :data:`ROBUST_SPREADS` order."""
        return {k: float(getattr(self, k)) for k in ROBUST_SPREADS}

    @property
    def active(self) -> tuple[str, ...]:
        """The spread keys that are > 0 (the family's perturbation axes)."""
        return tuple(k for k, v in self.spreads.items() if v > 0.0)

    @property
    def enabled(self) -> bool:
        """True when some spread is > 0 (a family of ``members`` models), else off."""
        return bool(self.active)


@pytree_dataclass
class Config:
    """Everything that defines one design: beam, patches, electronics, damping, controller.

    Attributes:
        beam: the structure.
        patches: actuator and sensor patches.
        signal_gain: Gc of the sensor signal conditioner [V/(C/s)] (paper: 100).
        rayleigh_alpha: alpha [1/s] of C* = alpha M* + beta K*.
        rayleigh_beta: beta [s].
        control: POF settings.
        disturbance_impulse: the design disturbance, a transverse tip impulse [N s] > 0
            (``[disturbance].impulse``), used by every command.
        voltage_limit: peak actuator drive voltage [V] > 0 (``[actuators].voltage_limit``).
        n_modes: number r of retained *bending* modes (static).
        disturbance_timing: ``"any"`` - the tap lands at a uniformly distributed instant of
            the output period (SPEC §16: the phase-averaged cost, the voltage limit for the
            worst arrival phase) - or ``"sample"``, exactly on a sampling instant (static).
        disturbance_duration: half-sine tap duration [s] >= 0; 0 = ideal impulse (static).
        sensor_amplifier: ``"current"`` (y = Gc dq/dt, the paper's) or ``"charge"``
            (y = Gq q) (static).
        charge_gain: Gq [V/C] of the charge amplifier (static).
        robust: the ``[robust]`` model family settings (static; off by default).
    """

    beam: Beam
    patches: Patches
    signal_gain: Any
    rayleigh_alpha: Any
    rayleigh_beta: Any
    control: Control
    disturbance_impulse: Any = 1e-4
    voltage_limit: Any = 200.0
    n_modes: int = static_field(default=3)
    disturbance_timing: str = static_field(default="any")
    disturbance_duration: float = static_field(default=5.0e-4)
    sensor_amplifier: str = static_field(default="current")
    charge_gain: float = static_field(default=1.0e9)
    robust: Robust = static_field(default=Robust())

    @property
    def frequency_ratio(self):
        """(r,) injection-pole frequency ratios (ones when not given)."""
        fr = self.control.frequency_ratio
        return np.ones(self.n_modes) if fr is None else fr

    def __post_init__(self):
        _rule("disturbance", "impulse").check(self.disturbance_impulse)
        _rule("actuators", "voltage_limit").check(self.voltage_limit)
        _rule("electronics", "signal_gain").check(self.signal_gain)
        _rule("damping", "alpha").check(self.rayleigh_alpha)
        _rule("damping", "beta").check(self.rayleigh_beta)
        _rule("model", "n_modes").check(self.n_modes)
        _rule("disturbance", "timing").check(self.disturbance_timing)
        _rule("disturbance", "duration").check(self.disturbance_duration)
        _rule("electronics", "amplifier").check(self.sensor_amplifier)
        _rule("electronics", "charge_gain").check(self.charge_gain)
        if not isinstance(self.robust, Robust):
            raise ConfigError(f"Config.robust={self.robust!r}: must be a jbeam.config.Robust")
        n_dof = 3 * self.beam.n_elements
        if self.n_modes > n_dof:
            raise ConfigError(
                f"[model].n_modes={self.n_modes}: must be an integer in 1..{n_dof} "
                f"(the model of [beam].n_elements={self.beam.n_elements} has {n_dof} DOFs)")
        for key in ("target_damping", "frequency_ratio"):
            v = _concrete(getattr(self.control, key))
            if v is not None and getattr(self.control, key) is not None \
                    and v.shape != (self.n_modes,):
                raise ConfigError(
                    f"[control].{key} has {v.size} entries; needs one per retained mode "
                    f"([model].n_modes={self.n_modes})")
        dm = self.control.designed_modes
        if dm is not None and any(not 1 <= i <= self.n_modes for i in dm):
            raise ConfigError(f"[control].designed_modes={list(dm)}: mode numbers must lie "
                              f"in 1..{self.n_modes} ([model].n_modes)")
        check_patch_layout(self.beam.length, self.patches.actuator_centres,
                           self.patches.sensor_centres, self.patches.length, overlap=False)


# --- TOML --------------------------------------------------------------------------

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
    check_plausible(merged)                # unit slips (jbeam.plausibility)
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
            src = "from file" if (section, key) in given else (
                "derived" if row.default is None else "default")
            if sources is not None:
                src = sources.get((section, key), "default")
            unit = f"[{row.unit}] " if row.unit else ""
            lines.append(f"{'# ' if comment else ''}{text:<40} # {unit}{row.help} ({src})")
    return "\n".join(lines) + "\n"


def config_poisson(config: Config) -> float:
    """The faces' Poisson ratio E / (2 G) - 1 implied by the effective moduli."""
    m = config.beam.top_face.material
    return round(float(m.youngs_modulus) / (2.0 * float(m.shear_modulus)) - 1.0, 12)


def schema_markdown() -> str:
    """The README's key list: a Markdown table generated from :data:`SCHEMA`."""
    rows = ["| key | type | unit | range | default | meaning |", "|---|---|---|---|---|---|"]
    for row in SCHEMA.values():
        default = row.derived if row.default is None else _toml_value(row.default)
        rows.append(f"| `{row.name}` | {row.type} | {row.unit or '-'} | "
                    f"{row.range.replace('|', 'or')} | {default} | {row.help} |")
    return "\n".join(rows) + "\n"


def paper_config() -> Config:
    """The beam and controller of Manjunath & Bandyopadhyay, Tables 1-2 (SPEC §9).

    Taken from the paper: L = 0.20 m, c = 0.02 m, 8 elements; faces t_f = 1 mm,
    E = 193.06 GPa, rho = 8030 kg/m^3 (Table 1 says aluminium; the numbers are steel's
    and are kept); core t_c = 1 mm, PZT E_p = 84.1 GPa, rho_p = 7900 kg/m^3
    (d31 = -274e-12 m/V is printed but shear actuation uses d15); actuators on elements
    2 and 4, sensors on 6 and 8, patch length 2.5 cm = element length; Gc = 100;
    Rayleigh alpha = 1e-3, beta = 1e-4 (Table 1; the paper's eigenvalues imply 1e-5);
    3 retained modes; tau = 0.004 s; N = 10.

    Assumed (not given by the paper):
      * foam core with zero stiffness and zero mass (the paper's text says so);
      * faces: Poisson ratio 0.3, so G = E / 2.6 = 74.25 GPa;
      * PZT-5H shear properties: G_p = 1/s55 = 23.0 GPa, d15 = 741e-12 m/V
        (e15 = d15 G_p = 17.04 C/m^2) - the paper's d31 is PZT-5H's;
      * shear correction kappa = 5/6;
      * injection-pole damping targets zeta = 0.05 for every mode (the paper does not
        say how it chose its poles);
      * patch edges not smoothed (smoothing = 0): the discrete layout exactly;
      * the tap is an ideal impulse (duration 0) landing exactly on a sampling instant
        (``[disturbance] timing = "sample"``), read by the current amplifier
        (``[electronics] amplifier = "current"``, y = Gc dq/dt), and K is the LMI's
        (``[control] gain = "lmi"``): the paper's setting, kept for the reproduction;
        jbeam's defaults (:func:`default_config`) differ.
    """
    return config_from_dict({"disturbance": {"timing": "sample", "duration": 0.0},
                             "electronics": {"amplifier": "current"},
                             "control": {"gain": "lmi"}})


def default_config() -> Config:
    """jbeam's default design problem: the paper's beam and layout (:func:`paper_config`)
    with the tap landing at any instant (``[disturbance] timing = "any"``, SPEC §16), a
    charge amplifier on the sensors (``[electronics] amplifier = "charge"``), a 0.5 ms
    half-sine tap (``[disturbance] duration``, an impact hammer's) and K optimized on the
    cost (``[control] gain = "optimal"``) - what an empty configuration file gives and
    what every command uses without ``--config``.

    Why not the paper's current amplifier: it reads strain *rate*, so an ideal tap read
    just before a sample is dominated by the fast FE modes' velocities; on the 48-state
    model the paper's own LMI design then drives 1.6e7 V (5.2e3 V on its 3-mode model),
    and no gain can pass the full-order voltage gate. Read as strain (charge), the same
    layout's LMI design peaks at 585 V on the full model against 584 V on the 3-mode one.
    With an ideal impulse the optimal gain of the best layout still reaches 484 V on the
    full-order model (200 V on the 3-mode one); with the 0.5 ms tap, 206 V.
    """
    return config_from_dict({})
