"""Configuration: frozen dataclass pytrees for the beam, its patches and its controller.

Physical numbers are array leaves (traceable, differentiable, vmappable); integers that
set array shapes (``n_elements``, ``n_modes``, ``N``) and model options are static
fields. Validation runs in ``__post_init__`` on concrete values only, so JAX can rebuild
these objects with tracers inside ``jit``/``vmap``/``grad``.

Units are SI throughout: m, Pa, kg/m^3, m/V, s.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jbeam.errors import ConfigError
from jbeam.pytree import pytree_dataclass, static_field

__all__ = [
    "Material",
    "PiezoMaterial",
    "Layer",
    "Beam",
    "Patches",
    "Control",
    "Config",
    "paper_config",
    "config_from_dict",
    "load_config",
    "element_centres",
    "DEFAULTS",
]


def _concrete(value) -> np.ndarray | None:
    """The value as a float array if it is concrete (not a tracer/placeholder), else None."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None


def _check(name: str, value, *, positive: bool = False, nonnegative: bool = False,
           unit: str = "") -> None:
    arr = _concrete(value)
    if arr is None:
        return
    shown = arr.tolist()
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name}={shown} {unit}: must be finite".replace("  ", " "))
    if positive and np.any(arr <= 0):
        raise ConfigError(f"{name}={shown} {unit}: must be > 0".replace("  ", " "))
    if nonnegative and np.any(arr < 0):
        raise ConfigError(f"{name}={shown} {unit}: must be >= 0".replace("  ", " "))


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
        _check("youngs_modulus", self.youngs_modulus, nonnegative=True, unit="Pa")
        _check("shear_modulus", self.shear_modulus, nonnegative=True, unit="Pa")
        _check("density", self.density, nonnegative=True, unit="kg/m^3")

    @classmethod
    def isotropic(cls, youngs_modulus, poisson, density) -> Material:
        """Material with ``G = E / (2 (1 + poisson))``."""
        if not -1.0 < poisson < 0.5:
            raise ConfigError(f"poisson={poisson}: must lie in (-1, 0.5)")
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
        _check("piezo.youngs_modulus", self.youngs_modulus, positive=True, unit="Pa")
        _check("piezo.shear_modulus", self.shear_modulus, positive=True, unit="Pa")
        _check("piezo.density", self.density, positive=True, unit="kg/m^3")
        _check("piezo.d15", self.d15, unit="m/V")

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
        _check("layer thickness", self.thickness, positive=True, unit="m")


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
        _check("beam.length", self.length, positive=True, unit="m")
        _check("beam.width", self.width, positive=True, unit="m")
        _check("piezo.thickness (core)", self.core_thickness, positive=True, unit="m")
        k = _concrete(self.shear_correction)
        if k is not None and not np.all((k > 0.0) & (k <= 1.0)):
            raise ConfigError(f"beam.shear_correction={k.tolist()}: must lie in (0, 1]")
        if not isinstance(self.n_elements, int) or isinstance(self.n_elements, bool) \
                or self.n_elements < 1:
            raise ConfigError(f"beam.n_elements={self.n_elements!r}: must be an integer >= 1")
        for name, layer in (("faces (bottom)", self.bottom_face), ("faces (top)", self.top_face)):
            _check(f"{name}.youngs_modulus", layer.material.youngs_modulus, positive=True,
                   unit="Pa")
            _check(f"{name}.shear_modulus", layer.material.shear_modulus, positive=True,
                   unit="Pa")
            _check(f"{name}.density", layer.material.density, positive=True, unit="kg/m^3")

    @property
    def element_length(self):
        """l = L / n_elements [m]."""
        return self.length / self.n_elements


def element_centres(beam: Beam, elements: Sequence[int]) -> np.ndarray:
    """Mid-points [m] of 1-based ``elements``; validates the numbers."""
    elements = list(elements)
    for e in elements:
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) \
                or not 1 <= e <= beam.n_elements:
            raise ConfigError(
                f"patch element {e!r}: must be an integer in 1..{beam.n_elements} "
                "(elements are numbered from the clamp)")
    l = float(beam.length) / beam.n_elements
    return (np.asarray(elements, dtype=float) - 0.5) * l


@pytree_dataclass
class Patches:
    """Piezo patches: continuous centres; a discrete element layout is the special case.

    Attributes:
        actuator_centres: (m,) actuator patch centres x_j [m].
        sensor_centres: (p,) sensor patch centres [m].
        length: patch length l_p [m] > 0 (the element length for a discrete layout).
        smoothing: width sigma [m] of the Gaussian that smooths the patch edges in the
            relaxed coverage (static; 0 = exact overlap, see
            :func:`jbeam.assembly.patch_coverage`).
    """

    actuator_centres: Any
    sensor_centres: Any
    length: Any
    smoothing: float = static_field(default=0.0)

    def __post_init__(self):
        _check("patches.length", self.length, positive=True, unit="m")
        _check("patches.actuator_centres", self.actuator_centres, unit="m")
        _check("patches.sensor_centres", self.sensor_centres, unit="m")
        if not (isinstance(self.smoothing, (int, float)) and self.smoothing >= 0
                and math.isfinite(self.smoothing)):
            raise ConfigError(f"patches.smoothing={self.smoothing!r}: must be a float >= 0 m")

    @classmethod
    def from_elements(cls, beam: Beam, actuators: Sequence[int], sensors: Sequence[int],
                      length=None, smoothing: float = 0.0) -> Patches:
        """Discrete layout: one patch centred on each listed (1-based) element.

        Raises:
            ConfigError: an element number out of range, or two patches on one element.
        """
        both = list(actuators) + list(sensors)
        seen = set()
        for e in both:
            if e in seen:
                raise ConfigError(
                    f"patches: element {e} carries two patches (actuators={list(actuators)}, "
                    f"sensors={list(sensors)}); each element's core holds at most one")
            seen.add(e)
        length = float(beam.length) / beam.n_elements if length is None else length
        return cls(element_centres(beam, actuators), element_centres(beam, sensors),
                   length, smoothing)

    @property
    def n_actuators(self) -> int:
        return int(np.shape(self.actuator_centres)[-1]) if np.ndim(self.actuator_centres) else 0

    @property
    def n_sensors(self) -> int:
        return int(np.shape(self.sensor_centres)[-1]) if np.ndim(self.sensor_centres) else 0


@pytree_dataclass
class Control:
    """Periodic-output-feedback settings.

    Attributes:
        tau: output-sampling interval tau [s] > 0.
        target_damping: (r,) damping ratio targets zeta_i in (0, 1) of the injection poles.
        frequency_ratio: (r,) natural frequency of each injection pole over the mode's
            open-loop frequency (> 0; 1 keeps it). None = all ones.
        N: number of sub-intervals of tau (static), >= 1; Delta = tau / N.
        injection: route to G (static): ``"robust"`` (``place_poles``) or
            ``"parametric"`` (eigenstructure assignment with the default free vectors).
        refine_steps: gradient steps of LQ-optimal refinement of the LMI gain K on the
            design loss (static; 0 = the paper's method, K from the LMI alone).
        designed_modes: 1-based retained modes whose poles the controller moves (static
            tuple); None = every coupled, underdamped mode that does not decay by 1e-3
            within tau (see :func:`jbeam.design.designed_modes`); the others keep their
            open-loop poles and the design is done around them.
    """

    tau: Any
    target_damping: Any
    frequency_ratio: Any = None
    N: int = static_field(default=10)
    injection: str = static_field(default="robust")
    refine_steps: int = static_field(default=0)
    designed_modes: tuple[int, ...] | None = static_field(default=None)

    def __post_init__(self):
        _check("control.tau", self.tau, positive=True, unit="s")
        if self.frequency_ratio is not None:
            _check("control.frequency_ratio", self.frequency_ratio, positive=True)
        if self.injection not in ("robust", "parametric"):
            raise ConfigError(f"control.injection={self.injection!r}: must be 'robust' or "
                              "'parametric'")
        if isinstance(self.refine_steps, bool) or not isinstance(self.refine_steps, int) \
                or self.refine_steps < 0:
            raise ConfigError(f"control.refine_steps={self.refine_steps!r}: must be an "
                              "integer >= 0")
        z = _concrete(self.target_damping)
        if z is not None and (np.any(z <= 0) or np.any(z >= 1) or not np.all(np.isfinite(z))):
            raise ConfigError(
                f"control.target_damping={z.tolist()}: every entry must lie in (0, 1)")
        if isinstance(self.N, bool) or not isinstance(self.N, int) or self.N < 1:
            raise ConfigError(f"control.N={self.N!r}: must be an integer >= 1")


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

    @property
    def frequency_ratio(self):
        """(r,) injection-pole frequency ratios (ones when not given)."""
        fr = self.control.frequency_ratio
        return np.ones(self.n_modes) if fr is None else fr

    def __post_init__(self):
        _check("disturbance.impulse", self.disturbance_impulse, positive=True, unit="N s")
        _check("actuators.voltage_limit", self.voltage_limit, positive=True, unit="V")
        _check("electronics.signal_gain", self.signal_gain, positive=True)
        _check("damping.alpha", self.rayleigh_alpha, nonnegative=True, unit="1/s")
        _check("damping.beta", self.rayleigh_beta, nonnegative=True, unit="s")
        n_dof = 3 * self.beam.n_elements
        if isinstance(self.n_modes, bool) or not isinstance(self.n_modes, int) \
                or not 1 <= self.n_modes <= n_dof:
            raise ConfigError(
                f"model.n_modes={self.n_modes!r}: must be an integer in 1..{n_dof} "
                f"(the model has {n_dof} DOFs)")
        z = _concrete(self.control.target_damping)
        if z is not None and z.shape != (self.n_modes,):
            raise ConfigError(
                f"control.target_damping has {z.size} entries; needs one per retained mode "
                f"(model.n_modes={self.n_modes})")
        dm = self.control.designed_modes
        if dm is not None and any(not 1 <= i <= self.n_modes for i in dm):
            raise ConfigError(f"control.designed_modes={list(dm)}: mode numbers must lie in "
                              f"1..{self.n_modes} (model.n_modes)")
        fr = _concrete(self.control.frequency_ratio) if self.control.frequency_ratio \
            is not None else None
        if fr is not None and fr.shape != (self.n_modes,):
            raise ConfigError(
                f"control.frequency_ratio has {fr.size} entries; needs one per retained mode "
                f"(model.n_modes={self.n_modes})")
        L = _concrete(self.beam.length)
        lp = _concrete(self.patches.length)
        if L is not None and lp is not None:
            if lp > L:
                raise ConfigError(f"patches.length={float(lp)} m: must not exceed the beam "
                                  f"length {float(L)} m")
            lo, hi = lp / 2, L - lp / 2
            for name, centres in (("actuator", self.patches.actuator_centres),
                                  ("sensor", self.patches.sensor_centres)):
                c = _concrete(centres)
                if c is None:
                    continue
                for x in np.atleast_1d(c):
                    if not lo - 1e-12 <= x <= hi + 1e-12:
                        raise ConfigError(
                            f"{name} patch centre x={x:.6g} m lies outside the beam "
                            f"[{lo:.6g}, {hi:.6g}] m (patch length {float(lp):.6g} m)")


# --- TOML --------------------------------------------------------------------------

#: Every TOML key with its default (the paper's value, SPEC §13). ``None`` = derived.
DEFAULTS: dict[str, dict[str, Any]] = {
    "beam": {"length": 0.20, "width": 0.02, "n_elements": 8,
             "shear_correction": 5.0 / 6.0},
    "faces": {"thickness": 1.0e-3, "youngs_modulus": 193.06e9, "poisson": 0.3,
              "shear_modulus": None, "density": 8030.0},
    "piezo": {"thickness": 1.0e-3, "youngs_modulus": 84.1e9, "shear_modulus": 23.0e9,
              "density": 7900.0, "d15": 741e-12},
    "foam": {"youngs_modulus": 0.0, "shear_modulus": 0.0, "density": 0.0},
    "patches": {"actuators": [2, 4], "sensors": [6, 8], "length": None},
    "electronics": {"signal_gain": 100.0},
    "damping": {"alpha": 1.0e-3, "beta": 1.0e-4},
    "model": {"n_modes": 3},
    "control": {"tau": 0.004, "N": 10, "target_damping": None, "frequency_ratio": None,
                "injection": "robust", "refine_steps": 0, "designed_modes": None},
    "disturbance": {"impulse": 1.0e-4},
    "actuators": {"voltage_limit": 200.0},
}

_INTEGER_KEYS = {("beam", "n_elements"), ("model", "n_modes"), ("control", "N"),
                 ("control", "refine_steps")}
_LIST_KEYS = {("patches", "actuators"), ("patches", "sensors"), ("control", "target_damping"),
              ("control", "frequency_ratio"), ("control", "designed_modes")}
_STRING_KEYS = {("control", "injection")}


def _number(section: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"[{section}].{key}={value!r}: must be a number")
    if not math.isfinite(value):
        raise ConfigError(f"[{section}].{key}={value!r}: must be finite")
    return float(value)


def _range(section: str, key: str, value: float, *, positive: bool) -> float:
    if positive and value <= 0:
        raise ConfigError(f"[{section}].{key}={value}: must be > 0")
    if not positive and value < 0:
        raise ConfigError(f"[{section}].{key}={value}: must be >= 0")
    return value


def config_from_dict(data: Mapping[str, Mapping[str, Any]]) -> Config:
    """Build a :class:`Config` from a parsed TOML mapping (SPEC §13).

    Missing keys take the paper's values; unknown sections or keys, wrong types and
    out-of-range values raise :class:`ConfigError` naming ``[section].key``.
    """
    merged: dict[str, dict[str, Any]] = {s: dict(v) for s, v in DEFAULTS.items()}
    for section, table in data.items():
        if section not in DEFAULTS:
            raise ConfigError(f"unknown section [{section}]; allowed: {sorted(DEFAULTS)}")
        if not isinstance(table, Mapping):
            raise ConfigError(f"[{section}] must be a table, got {table!r}")
        for key, value in table.items():
            if key not in DEFAULTS[section]:
                raise ConfigError(f"unknown key [{section}].{key}; allowed in [{section}]: "
                                  f"{sorted(DEFAULTS[section])}")
            if (section, key) in _STRING_KEYS:
                if not isinstance(value, str):
                    raise ConfigError(f"[{section}].{key}={value!r}: must be a string")
            elif (section, key) in _INTEGER_KEYS:
                low = 0 if key == "refine_steps" else 1
                if isinstance(value, bool) or not isinstance(value, int) or value < low:
                    raise ConfigError(f"[{section}].{key}={value!r}: must be an integer "
                                      f">= {low}")
            elif (section, key) in _LIST_KEYS:
                if not isinstance(value, list):
                    raise ConfigError(f"[{section}].{key}={value!r}: must be a list")
                if key == "target_damping":
                    value = [_number(section, key, v) for v in value]
                    if any(not 0 < v < 1 for v in value):
                        raise ConfigError(
                            f"[{section}].{key}={value}: every entry must lie in (0, 1)")
                elif key == "designed_modes":
                    if any(isinstance(v, bool) or not isinstance(v, int) or v < 1
                           for v in value) or len(set(value)) != len(value) or not value:
                        raise ConfigError(f"[{section}].{key}={value!r}: must be distinct "
                                          "1-based mode numbers (at least one)")
                    value = tuple(sorted(value))
                elif key == "frequency_ratio":
                    value = [_number(section, key, v) for v in value]
                    if any(not v > 0 for v in value):
                        raise ConfigError(f"[{section}].{key}={value}: every entry must be > 0")
            else:
                positive = not (section == "foam" or (section, key) in {
                    ("damping", "alpha"), ("damping", "beta"), ("piezo", "d15"),
                    ("faces", "poisson")})
                value = _number(section, key, value)
                if (section, key) == ("faces", "poisson"):
                    if not -1.0 < value < 0.5:
                        raise ConfigError(f"[faces].poisson={value}: must lie in (-1, 0.5)")
                elif (section, key) != ("piezo", "d15"):
                    value = _range(section, key, value, positive=positive)
                if (section, key) == ("beam", "shear_correction") and value > 1:
                    raise ConfigError(f"[beam].shear_correction={value}: must lie in (0, 1]")
            merged[section][key] = value

    b, f, pz, fo = merged["beam"], merged["faces"], merged["piezo"], merged["foam"]
    face_g = f["shear_modulus"]
    face = (Material(f["youngs_modulus"], face_g, f["density"]) if face_g is not None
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
    for key in ("actuators", "sensors"):
        for e in p[key]:
            if isinstance(e, bool) or not isinstance(e, int) or not 1 <= e <= beam.n_elements:
                raise ConfigError(f"[patches].{key} entry {e!r}: must be an integer in "
                                  f"1..{beam.n_elements} (elements numbered from the clamp)")
    try:
        patches = Patches.from_elements(beam, p["actuators"], p["sensors"], p["length"])
    except ConfigError as exc:
        raise ConfigError(f"[patches]: {exc}") from None
    n_modes = merged["model"]["n_modes"]
    c = merged["control"]
    zeta = c["target_damping"] if c["target_damping"] is not None else [0.05] * n_modes
    if len(zeta) != n_modes:
        raise ConfigError(f"[control].target_damping has {len(zeta)} entries; needs "
                          f"[model].n_modes={n_modes}")
    fr = c["frequency_ratio"]
    if fr is not None and len(fr) != n_modes:
        raise ConfigError(f"[control].frequency_ratio has {len(fr)} entries; needs "
                          f"[model].n_modes={n_modes}")
    try:
        control = Control(c["tau"], np.asarray(zeta, dtype=float),
                          None if fr is None else np.asarray(fr, dtype=float), c["N"],
                          injection=c["injection"], refine_steps=c["refine_steps"],
                          designed_modes=c["designed_modes"])
    except ConfigError as exc:
        raise ConfigError(f"[control]: {exc}") from None
    return Config(
        beam=beam, patches=patches, signal_gain=merged["electronics"]["signal_gain"],
        rayleigh_alpha=merged["damping"]["alpha"], rayleigh_beta=merged["damping"]["beta"],
        control=control, disturbance_impulse=merged["disturbance"]["impulse"],
        voltage_limit=merged["actuators"]["voltage_limit"], n_modes=n_modes)


def load_config(path: str | Path) -> Config:
    """Read a TOML configuration file (SPEC §13); an empty file is the paper's beam.

    Raises:
        ConfigError: missing/unreadable file, TOML syntax error, unknown key, bad value.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    return config_from_dict(data)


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
      * patch edges not smoothed (smoothing = 0): the discrete layout exactly.
    """
    return config_from_dict({})
