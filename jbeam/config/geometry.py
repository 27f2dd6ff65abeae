"""Patch geometry, checked in one place: every patch on the beam, none over the clamp
or past the free end, none overlapping another (:func:`check_patch_layout`).
"""

from __future__ import annotations

import math

import numpy as np

from jbeam.config.schema import _concrete
from jbeam.errors import ConfigError

__all__ = ["check_patch_layout"]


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
