"""Plausible physical ranges: a unit slip is refused, not designed (issue 19, item 7).

The schema (:data:`jbeam.config.SCHEMA`) says what is *allowed* (``> 0``, ``(0, 1]``);
this table says what is *plausible* for a smart sandwich beam made of any real material,
so that a value typed in the wrong unit - ``[piezo] d15 = 741`` (pm/V without
``e-12``), ``[beam] width = 20`` (mm as m), ``[faces] youngs_modulus = 193.06`` (GPa
as Pa) - is refused with one line naming ``[section].key``, the value, the plausible
range and the likely intended value, instead of designing a 20 m-wide beam or printing
NaN frequencies. The ranges are generous (every engineering material, beams from a
millimetre to 100 m); a value outside them is nowhere near a real one. A value of 0
where the schema allows it (foam, ``d15``) is a deliberate choice and passes.

Called once from :func:`jbeam.config.config_from_dict` on the parsed values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from jbeam.config.schema import DEFAULTS
from jbeam.errors import ConfigError

__all__ = ["PLAUSIBLE", "MIN_SLENDERNESS", "check_plausible", "plausible_range"]

# (section, key) -> (low, high, unit, what it covers); |value| is compared for d15
_LENGTH = (1e-3, 100.0, "m", "beams from a millimetre to 100 m")
_THICK = (1e-6, 1.0, "m", "layers from a micrometre to a metre")
_MODULUS = (1e8, 1.5e12, "Pa", "structural polymers to diamond")
_DENSITY = (100.0, 25e3, "kg/m^3", "balsa to osmium")

PLAUSIBLE: dict[tuple[str, str], tuple[float, float, str, str]] = {
    ("beam", "length"): _LENGTH,
    ("beam", "width"): (1e-4, 10.0, "m", "strips from 0.1 mm to 10 m"),
    ("beam", "shear_correction"): (0.01, 1.0, "", "Timoshenko shear correction factors"),
    ("faces", "thickness"): _THICK,
    ("faces", "youngs_modulus"): _MODULUS,
    ("faces", "shear_modulus"): _MODULUS,
    ("faces", "density"): _DENSITY,
    ("piezo", "thickness"): _THICK,
    ("piezo", "youngs_modulus"): _MODULUS,
    ("piezo", "shear_modulus"): _MODULUS,
    ("piezo", "density"): (1000.0, 25e3, "kg/m^3", "piezo polymers to ceramics"),
    ("piezo", "d15"): (1e-13, 1e-7, "m/V", "every piezoelectric material, |d15|"),
    ("foam", "youngs_modulus"): (1e3, 1.5e12, "Pa", "soft foams to diamond"),
    ("foam", "shear_modulus"): (1e3, 1.5e12, "Pa", "soft foams to diamond"),
    ("foam", "density"): (1.0, 25e3, "kg/m^3", "aerogels to osmium"),
    ("patches", "length"): _LENGTH,
    ("control", "tau"): (1e-7, 100.0, "s", "sampling intervals from 0.1 us to 100 s"),
    ("disturbance", "impulse"): (1e-12, 1e4, "N s", "taps to hammer blows"),
    ("actuators", "voltage_limit"): (1e-3, 1e6, "V", "millivolts to a megavolt"),
}

#: keys where 0 is a deliberate choice (no foam, a non-piezoelectric core)
_ZERO_OK = {("foam", "youngs_modulus"), ("foam", "shear_modulus"), ("foam", "density"),
            ("piezo", "d15")}



def plausible_range(section: str, key: str) -> tuple[float, float, str, str] | None:
    """(low, high, unit, what) of ``[section].key``, None when no range applies."""
    return PLAUSIBLE.get((section, key))


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def _intended(x: float, lo: float, hi: float, ref: float | None) -> tuple[float, int] | None:
    """The value rescaled by 10^(3k), k = +-1..+-4, that lands in [lo, hi] - the one
    closest to ``ref`` (the paper's value; the range's geometric middle without one) -
    with its exponent; None if none does."""
    mid = abs(ref) if ref else math.sqrt(lo * hi)
    best = None
    for k in (3, 6, 9, 12, -3, -6, -9, -12):
        y = abs(x) * 10.0 ** (-k)
        if lo <= y <= hi and (best is None or abs(math.log(y / mid)) <
                              abs(math.log(abs(best[0]) / mid))):
            best = (math.copysign(y, x), k)
    return best


def check_plausible(values: Mapping[str, Mapping[str, Any]]) -> None:
    """Refuse a value outside its plausible range (see the module docstring).

    Args:
        values: ``{section: {key: value}}`` as parsed (schema-checked, defaults filled
            in; ``None`` for a derived key, which is skipped).

    Raises:
        ConfigError: one line naming ``[section].key``, the value, the plausible range
        and, when a power of 1000 brings it into range, the likely intended value.
    """
    for (section, key), (lo, hi, unit, what) in PLAUSIBLE.items():
        value = values.get(section, {}).get(key)
        if value is None or isinstance(value, (bool, str)):
            continue
        x = float(value)
        if not math.isfinite(x) or ((section, key) in _ZERO_OK and x == 0.0):
            continue
        if lo <= abs(x) <= hi:
            continue
        u = f" {unit}" if unit else ""
        msg = (f"[{section}].{key}={_fmt(x)}{u} is implausible: the plausible range is "
               f"{_fmt(lo)}..{_fmt(hi)}{u} ({what})")
        ref = DEFAULTS.get(section, {}).get(key)
        guess = _intended(x, lo, hi, ref if isinstance(ref, (int, float)) else None)
        if guess is not None:
            y, k = guess
            msg += f"; did you mean {_fmt(y)}{u} ({_fmt(x)} x 1e{-k}, a unit prefix slip)?"
        raise ConfigError(msg)
    _check_slender(values)


#: the least length / thickness a Timoshenko beam model describes (thick beams included)
MIN_SLENDERNESS = 2.0


def _check_slender(values: Mapping[str, Mapping[str, Any]]) -> None:
    """Refuse a "beam" thicker than half its length (``[faces].thickness = 1`` m on a
    0.2 m beam: every mode is then overdamped and the design fails for a reason that
    says nothing about the thickness), naming the layer that makes it so and, when
    1e-3 of it fits, the likely intended value."""
    try:
        L = float(values["beam"]["length"])
        tf, tc = float(values["faces"]["thickness"]), float(values["piezo"]["thickness"])
    except (KeyError, TypeError, ValueError):
        return
    h = 2.0 * tf + tc
    if not (math.isfinite(L) and math.isfinite(h) and h > 0) or L / h >= MIN_SLENDERNESS:
        return
    key, t = (("faces", "thickness"), tf) if 2.0 * tf >= tc else (("piezo", "thickness"), tc)
    msg = (f"[{key[0]}].{key[1]}={_fmt(t)} m is implausible: the sandwich (2 x "
           f"[faces].thickness + [piezo].thickness) is {_fmt(h)} m thick on a {_fmt(L)} m "
           f"beam (length / thickness = {L / h:.3g}, below {MIN_SLENDERNESS:g}): not a beam")
    small = h - (2.0 if key[0] == "faces" else 1.0) * t * (1.0 - 1e-3)
    if L / small >= 10 * MIN_SLENDERNESS:
        msg += f"; did you mean {_fmt(t * 1e-3)} m ({_fmt(t)} x 1e-3, mm typed as m)?"
    raise ConfigError(msg)
