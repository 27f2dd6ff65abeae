"""The configuration as frozen dataclass pytrees: materials, layers, the beam, patches,
the controller, the ``[robust]`` model family, and :class:`Config`, which holds them.

Physical numbers are array leaves (traceable, differentiable, vmappable); integers that
set array shapes (``n_elements``, ``n_modes``, ``N``) and model options are static
fields. Validation runs in ``__post_init__`` on concrete values only (against the
:data:`~jbeam.config.schema.SCHEMA` rows), so JAX can rebuild these objects with tracers
inside ``jit``/``vmap``/``grad``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
import numpy as np

from jbeam.config.geometry import check_patch_layout
from jbeam.config.schema import SCHEMA, _concrete, _rule
from jbeam.errors import ConfigError
from jbeam.pytree import pytree_dataclass, static_field

__all__ = ["Material", "PiezoMaterial", "Layer", "Beam", "element_centres", "Patches", "Control",
           "ROBUST_SPREADS", "Robust", "Config"]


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

    ``n_cells`` defaults to the beam's FE mesh (``beam.n_elements``). Each is written
    as its shortest decimal where that is the mid-point to 1e-12 of a cell (``0.0125``,
    not ``(1 - 1/2) * 0.3 / 12 = 0.012499999999999999``), so a layout reads as typed.
    """
    n = beam.n_elements if n_cells is None else n_cells
    elements = list(elements)
    for e in elements:
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) or not 1 <= e <= n:
            raise ConfigError(
                f"patch element {e!r}: must be an integer in 1..{n} (cells of a {n}-cell "
                "grid, numbered from the clamp)")
    l = float(beam.length) / n
    return shortest_decimals((np.asarray(elements, dtype=float) - 0.5) * l, l)


def layout_cells(beam: Beam, patch_length: float) -> int:
    """Cells of a discrete layout: how many patch-long cells the beam divides into, where
    the patch is a whole fraction of the beam and each cell a whole number of elements
    (so a layout of cells is built exactly on the FE mesh); 0 where there are none.
    Element-sized patches: the elements themselves (``beam.n_elements``)."""
    n_el = int(beam.n_elements)
    k = float(beam.length) / float(patch_length)
    n = int(round(k))
    if n < 1 or abs(k - n) > 1e-9 * k or n_el % n:
        return 0
    return n


def shortest_decimals(values, scale: float) -> np.ndarray:
    """``values`` with each one written as its shortest decimal (12 significant digits)
    where that is within ``1e-12 scale`` of it (``0.0125`` for
    ``0.012499999999999999``), else unchanged."""
    values = np.asarray(values, dtype=float)
    short = np.asarray([float(f"{c:.12g}") for c in values.ravel()]).reshape(values.shape)
    return np.where(np.abs(short - values) <= 1e-12 * scale, short, values)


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

    @property
    def centres(self):
        """(m + p,) every patch centre [m]: the actuators', then the sensors' (traceable)."""
        return jnp.concatenate([jnp.atleast_1d(self.actuator_centres),
                                jnp.atleast_1d(self.sensor_centres)])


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
        sensor_amplifier: ``"charge"`` (y = Gq q, the default) or ``"current"``
            (y = Gc dq/dt, the paper's) (static).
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
    sensor_amplifier: str = static_field(default="charge")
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
