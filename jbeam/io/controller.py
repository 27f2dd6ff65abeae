"""The controller on disk: ``controller.json``, ``plant.npz`` and a loadable ``best.toml``.

``controller.json`` (SPEC §14) is the certified gain in a form other tools can load::

    {"format": "jbeam-pof-controller", "version": 2,
     "layout": {"actuator_centres_m", "sensor_centres_m", "patch_length_m",
                "actuators", "sensors" (element numbers where patches are elements)},
     "tau_s", "Delta_s", "N",
     "K_blocks_V_per_V": N x m x p   (block l applied on sub-interval l),
     "G": n x p, "poles": [[re, im], ...] (discrete, at tau: the injection poles G was
     designed for - the paper's route, with "target_damping", "frequency_ratio"; a mode
     whose target is below its open-loop damping keeps its open-loop pole, and
     "design_notes" says which),
     "poles_K": [[re, im], ...] (the deployed loop's: eig(Phi_tau + Gamma_N K C) on the
     design model),
     "designed_for": {...}   (design_description: sensor chain, disturbance, design
                              model, voltage limit, and "plant": plant_record),
     "units", "conventions", "certificate": {...}}

Law: the outputs are sampled at ``t = k tau``; on ``[k tau + l Delta, k tau + (l+1) Delta)``
the actuators hold ``u = K_l y(k tau)``. What ``y`` is - the sensor chain the gain
``K`` [V/V] was designed behind - is :func:`design_description`'s ``sensor_chain``, taken
from the configuration (``[electronics]``): a charge amplifier (``y = Gq q``) and a current
amplifier (``y = Gc dq/dt``) differ by orders of magnitude and by a time derivative, so a K
wired behind the other one is a different loop. ``plant.npz`` carries the same block
(``designed_for``, a JSON string), and :mod:`jbeam.io.interop` refuses to pair a controller
and a plant built for different sensor chains - or for another plant: ``designed_for["plant"]``
(:func:`plant_record`) records what the model ``plant.npz`` holds is built from (the beam and
its materials, the FE mesh, the patch centres and length, the damping, the design model's
modes, the sensor chain, tau and N) with a ``fingerprint`` of it, and
:func:`jbeam.io.interop.check_pair` compares it field by field. Files written before the
record existed (version 1: no ``designed_for``; version 2 before ``designed_for["plant"]``)
load; their pairing is checked on what they do carry (tau, N, the sizes; the sensor chain
and the design model where ``designed_for`` exists) and a warning says the rest was not.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from jbeam.config import Config
    from jbeam.design.certify import CertifiedDesign

__all__ = ["controller_dict", "write_controller", "write_plant", "design_description",
           "plant_record", "plant_fingerprint", "sensor_chain_label", "conventions",
           "json_default", "strict_json", "dumps"]

#: controller.json's format version: 2 adds ``designed_for`` (version 1 files lack it);
#: ``designed_for["plant"]`` (:func:`plant_record`) is an optional key added within version 2
#: (files written before it lack it and still load)
VERSION = 2

_LAW = ("y sampled at t = k tau; u(t) = K_blocks[l] @ y(k tau) for t in "
        "[k tau + l Delta, k tau + (l + 1) Delta), l = 0..N-1")
_STATE = ("modal x = (g, gdot), mass-normalised bending modes, tip transverse component "
          "of each mode positive")
_NUMBERING = "elements 1..n_el from the clamp; x in m from the clamp"

UNITS = {"K_blocks_V_per_V": "V/V", "G": "state units per V", "tau_s": "s", "Delta_s": "s",
         "centres": "m", "voltage": "V", "impulse": "N s"}

#: the gain of each amplifier: (symbol, Config attribute, units)
_AMPLIFIER_GAIN = {"charge": ("Gq", "charge_gain", "V/C"),
                   "current": ("Gc", "signal_gain", "V s/C")}


def _short(x: float) -> str:
    """``x`` in a few significant digits, exponent without padding (1e9, 2.5e-4, 100)."""
    text = f"{float(x):.6g}"
    if "e" in text:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}e{int(exponent)}"
    return text


def sensor_chain_label(chain: dict) -> str:
    """A sensor chain (``design_description(...)["sensor_chain"]``) in words:
    ``"charge amplifier (Gq = 1e9 V/C)"``."""
    g = chain["gain"]
    return f"{chain['amplifier']} amplifier ({g['symbol']} = {_short(g['value'])} {g['units']})"


def _floats(x) -> float | list:
    """A config number or array as a float or a list of floats (JSON-ready)."""
    a = np.asarray(x, dtype=float)
    return float(a) if a.ndim == 0 else a.ravel().tolist()


def _centres(x) -> list:
    """Patch centres [m] as a list of floats (a scalar is one patch)."""
    return [float(v) for v in np.atleast_1d(np.asarray(x, dtype=float)).ravel()]


def _material(m, *, d15=False) -> dict:
    out = {"youngs_modulus_Pa": _floats(m.youngs_modulus),
           "shear_modulus_Pa": _floats(m.shear_modulus),
           "density_kg_per_m3": _floats(m.density)}
    if d15:
        out["d15_m_per_V"] = _floats(m.d15)
    return out


def _rounded(o):
    """``o`` with every float at 12 significant digits (what the fingerprint hashes, so a
    value rebuilt through TOML with a last-digit round-off keeps its fingerprint)."""
    if isinstance(o, dict):
        return {k: _rounded(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_rounded(v) for v in o]
    if isinstance(o, float):
        return float(f"{o:.12g}")
    return o


def plant_fingerprint(record: dict) -> str:
    """``"sha256:"`` + 16 hex digits of a :func:`plant_record` (its ``fingerprint`` key
    left out; floats at 12 significant digits, keys sorted): equal for the same plant."""
    body = {k: v for k, v in record.items() if k != "fingerprint"}
    text = json.dumps(_rounded(body), sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()[:16]


def plant_record(config: Config) -> dict:
    """What ``plant.npz``'s model is built from: ``designed_for["plant"]`` of
    ``controller.json`` and ``plant.npz``, compared field by field by
    :func:`jbeam.io.interop.check_pair` (a controller belongs to the plant built from the
    same record).

    Args:
        config: the design's configuration.

    Returns:
        JSON-ready dict (SI units in the key names): ``beam`` (``length_m``, ``width_m``,
        ``n_elements``, ``shear_correction``, ``core_thickness_m``, ``bottom_face`` and
        ``top_face`` (``thickness_m`` and the material), ``piezo`` (with ``d15_m_per_V``),
        ``foam``), ``patches`` (``actuator_centres_m``, ``sensor_centres_m``,
        ``length_m``, ``smoothing_m``), ``damping`` (``rayleigh_alpha_per_s``,
        ``rayleigh_beta_s``), ``design_model`` (``n_modes``), ``sensor_chain``
        (``amplifier``, ``gain`` [V/C or V s/C], ``gain_units``), ``sampling``
        (``tau_s``, ``N``), and ``fingerprint`` (:func:`plant_fingerprint` of the rest).
        The disturbance and the voltage limit are not in it: they change the certificate,
        not the plant.
    """
    beam, patches = config.beam, config.patches
    amp = str(config.sensor_amplifier)
    _, attr, units = _AMPLIFIER_GAIN[amp]

    def face(layer):
        return {"thickness_m": _floats(layer.thickness), **_material(layer.material)}

    record = {
        "beam": {"length_m": _floats(beam.length), "width_m": _floats(beam.width),
                 "n_elements": int(beam.n_elements),
                 "shear_correction": _floats(beam.shear_correction),
                 "core_thickness_m": _floats(beam.core_thickness),
                 "bottom_face": face(beam.bottom_face), "top_face": face(beam.top_face),
                 "piezo": _material(beam.piezo, d15=True), "foam": _material(beam.foam)},
        "patches": {"actuator_centres_m": _centres(patches.actuator_centres),
                    "sensor_centres_m": _centres(patches.sensor_centres),
                    "length_m": _floats(patches.length),
                    "smoothing_m": float(patches.smoothing)},
        "damping": {"rayleigh_alpha_per_s": _floats(config.rayleigh_alpha),
                    "rayleigh_beta_s": _floats(config.rayleigh_beta)},
        "design_model": {"n_modes": int(config.n_modes)},
        "sensor_chain": {"amplifier": amp, "gain": float(getattr(config, attr)),
                         "gain_units": units},
        "sampling": {"tau_s": _floats(config.control.tau), "N": int(config.control.N)},
    }
    record["fingerprint"] = plant_fingerprint(record)
    return record


def design_description(design: Config | CertifiedDesign) -> dict:
    """What a design was built for, from its configuration (never a constant): the block
    ``designed_for`` of ``controller.json``, ``plant.npz`` and ``optimize.json``'s ``best``.

    Args:
        design: a :class:`~jbeam.config.Config`, or a
            :class:`~jbeam.design.certify.CertifiedDesign` (its config; then the design
            model also says whether the full-order FE model was checked).

    Returns:
        JSON-ready dict:

        - ``sensor_chain``: ``amplifier`` (``"charge"`` or ``"current"``, ``[electronics]
          amplifier``), ``gain`` (``symbol``, ``value``, ``units``: Gq [V/C] or Gc
          [V s/C]), ``y`` (the formula of the sensor voltage y_j [V] the gain multiplies),
          ``q`` (what q_j is), ``reads`` (strain or strain rate, and which half of the
          state), ``sign``, ``filter`` (none is modelled), ``label`` (one line).
        - ``disturbance``: ``impulse_Ns``, ``duration_s`` (0 = ideal impulse), ``shape``,
          ``timing`` (``"any"`` or ``"sample"``) and what it means, ``acts`` (where).
        - ``design_model``: ``n_modes``, ``n_states``, ``n_elements``, ``modes``,
          ``full_order_check`` (``checked``: True / False / None = not known from a bare
          Config; ``model``: what the full-order model is), ``model_family`` (the
          ``[robust]`` family, None when off).
        - ``voltage_limit_V`` [V] and ``voltage_limit`` (what it bounds).
        - ``plant``: :func:`plant_record` - what the plant model is built from, with its
          ``fingerprint`` (what :func:`jbeam.io.interop.check_pair` compares).
    """
    config, checked = design, None
    if not hasattr(design, "beam") and hasattr(design, "config"):      # a CertifiedDesign
        config = design.config
        cert = getattr(design, "certificate", None)
        checked = None if cert is None else cert.rho_full is not None
    amp = str(config.sensor_amplifier)
    symbol, attr, units = _AMPLIFIER_GAIN[amp]
    gain = float(getattr(config, attr))
    e15 = float(config.beam.piezo.e15)
    b = float(config.beam.width)
    q = (f"q_j = e15 b int_(patch j) (theta + w') dx [C]: the shear-mode charge of sensor "
         f"patch j (e15 = d15 G_p = {_short(e15)} C/m^2, b = {_short(b)} m)")
    sense = "positive" if e15 > 0 else "negative"
    if amp == "charge":
        y = f"y_j = Gq q_j [V], Gq = {_short(gain)} V/C"
        reads = ("patch shear strain (the displacement half g of the state: "
                 "C = [Gq P^T T, 0])")
        sign = (f"y_j > 0 while the shear strain theta + w' over sensor patch j is "
                f"{sense} (e15 {'>' if e15 > 0 else '<'} 0)")
    else:
        y = f"y_j = Gc dq_j/dt [V], Gc = {_short(gain)} V s/C"
        reads = ("patch shear-strain rate (the velocity half gdot of the state: "
                 "C = [0, P^T T])")
        sign = (f"y_j > 0 while the shear strain theta + w' over sensor patch j "
                f"{'grows' if e15 > 0 else 'falls'} (e15 {'>' if e15 > 0 else '<'} 0)")
    chain = {"amplifier": amp, "gain": {"symbol": symbol, "value": gain, "units": units},
             "y": y, "q": q, "reads": reads, "sign": sign,
             "filter": "none: y is sampled unfiltered at t = k tau (no anti-aliasing "
                       "filter in the model)"}
    chain["label"] = sensor_chain_label(chain)

    r0, T = float(config.disturbance_impulse), float(config.disturbance_duration)
    timing = str(config.disturbance_timing)
    L, n_el = float(config.beam.length), int(config.beam.n_elements)
    disturbance = {
        "impulse_Ns": r0, "duration_s": T,
        "shape": ("ideal impulse: x(0+) = E r0" if T == 0 else
                  f"half sine f(t) = (pi r0 / 2T) sin(pi t / T) on [0, T], "
                  f"T = {_short(T * 1e3)} ms, r0 = {_short(r0)} N s"),
        "timing": timing,
        "timing_means": (
            "the tap starts at any instant of the output period (uniformly distributed): "
            "the cost is averaged over it, the voltage limit holds for the worst"
            if timing == "any" else
            "the tap lands exactly on a sampling instant (the paper's)"),
        "acts": (f"transverse force at the free tip (x = {_short(L)} m), along +w: "
                 "plant.npz's E column"),
    }
    n_modes = int(config.n_modes)
    rob = config.robust
    family = None
    if rob.enabled:
        family = {"members": int(rob.members), "seed": int(rob.seed),
                  "aggregate": str(rob.aggregate),
                  "spreads": {k: float(v) for k, v in rob.spreads.items() if v > 0}}
    model = {
        "n_modes": n_modes, "n_states": 2 * n_modes, "n_elements": n_el,
        "modes": (f"the {n_modes} lowest bending modes of the {n_el}-element FE model, "
                  "mass-normalised; state x = (g, gdot)"),
        "full_order_check": {
            "checked": checked,
            "model": (f"every mode of the same {n_el}-element FE model "
                      f"({3 * n_el} DOFs, {6 * n_el} states), the same sensor chain"),
        },
        "model_family": family,
    }
    return {"sensor_chain": chain, "disturbance": disturbance, "design_model": model,
            "voltage_limit_V": float(config.voltage_limit),
            "voltage_limit": ("peak |u| of every actuator [V] over the whole response to "
                              "the disturbance above"
                              + (", worst arrival phase" if timing == "any" else "")),
            "plant": plant_record(config)}


def conventions(description: dict) -> dict:
    """``controller.json``'s ``conventions`` for a :func:`design_description`: the law, the
    state, the numbering, and the signs - whose sensor part is the described amplifier's."""
    chain = description["sensor_chain"]
    return {
        "law": _LAW, "state": _STATE,
        "signs": ("positive actuator voltage induces positive shear strain "
                  f"(theta + w' > 0); sensor voltage {chain['y']} ({chain['amplifier']} "
                  f"amplifier), {chain['q']}; {chain['sign']}; tip load along +w"),
        "numbering": _NUMBERING,
    }



def _deployed_poles(cd) -> list:
    """The deployed loop's poles [[re, im], ...]: ``eig(Phi_tau + Gamma_N K C)`` of the
    certified gain on the design model (controller.json's ``poles`` are G's targets)."""
    sy = cd.design.systems
    M = (np.asarray(sy.Phi_tau) + np.asarray(sy.Gamma_N) @ np.asarray(cd.K)
         @ np.asarray(cd.design.ss.C))
    return [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(M)]

def controller_dict(cd: CertifiedDesign) -> dict:
    """The ``controller.json`` content of a certified design (see the module docstring)."""
    if cd.K is None:
        raise ValueError("no gain to export: the design step failed")
    cfg = cd.config
    described = design_description(cd)
    m, p = cd.design.ss.B.shape[1], cd.design.ss.C.shape[0]
    N, tau = int(cfg.control.N), float(cfg.control.tau)
    act = np.atleast_1d(np.asarray(cfg.patches.actuator_centres, dtype=float))
    sen = np.atleast_1d(np.asarray(cfg.patches.sensor_centres, dtype=float))
    l = float(cfg.beam.element_length)
    layout = {"actuator_centres_m": act.tolist(), "sensor_centres_m": sen.tolist(),
              "patch_length_m": float(cfg.patches.length),
              "beam_length_m": float(cfg.beam.length), "n_elements": cfg.beam.n_elements}
    if abs(float(cfg.patches.length) - l) <= 1e-9 * l:
        k = np.concatenate([act, sen]) / l + 0.5
        if np.all(np.abs(k - np.round(k)) < 1e-6):
            layout["actuators"] = [int(v) for v in np.round(act / l + 0.5)]
            layout["sensors"] = [int(v) for v in np.round(sen / l + 0.5)]
    return {
        "format": "jbeam-pof-controller", "version": VERSION, "layout": layout,
        "tau_s": tau, "Delta_s": tau / N, "N": N, "m_actuators": m, "p_sensors": p,
        "K_blocks_V_per_V": np.asarray(cd.K).reshape(N, m, p).tolist(),
        "G": np.asarray(cd.design.G).tolist(),
        "poles": [[float(z.real), float(z.imag)] for z in np.asarray(cd.design.poles)],
        "poles_K": _deployed_poles(cd),
        "target_damping": np.asarray(cfg.control.target_damping, dtype=float).tolist(),
        "frequency_ratio": np.asarray(cfg.frequency_ratio, dtype=float).tolist(),
        "design_notes": [str(n) for n in cd.design.notes],
        "gain": cd.gain, "designed_for": described, "units": UNITS,
        "conventions": conventions(described),
        "certificate": cd.summary(),
    }


def write_controller(cd: CertifiedDesign, path: str | Path) -> Path:
    """Write ``controller.json``."""
    path = Path(path)
    path.write_text(dumps(controller_dict(cd), indent=1))
    return path


def write_plant(cd: CertifiedDesign, path: str | Path) -> Path:
    """Write ``plant.npz``: A, B, C, D, E (continuous modal model), Phi_tau, Gamma_tau,
    Phi_Delta, Gamma_Delta, Gamma_N (sampled), omega [rad/s], zeta, and ``designed_for``:
    :func:`design_description` as a JSON string (a 0-d unicode array, read without
    pickle: ``json.loads(str(np.load(path)["designed_for"]))``)."""
    d = cd.design
    sy = d.systems
    np.savez(Path(path), A=np.asarray(d.ss.A), B=np.asarray(d.ss.B), C=np.asarray(d.ss.C),
             D=np.asarray(d.ss.D), E=np.asarray(d.ss.E), C_tip=np.asarray(d.ss.C_tip),
             Phi_tau=np.asarray(sy.Phi_tau), Gamma_tau=np.asarray(sy.Gamma_tau),
             Phi_Delta=np.asarray(sy.Phi), Gamma_Delta=np.asarray(sy.Gamma),
             Gamma_N=np.asarray(sy.Gamma_N), omega=np.asarray(d.ss.omega),
             zeta=np.asarray(d.ss.zeta), tau=d.tau, N=d.N,
             designed_for=np.array(dumps(design_description(cd))))
    return Path(path)


def json_default(o):
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def strict_json(o):
    """``o`` as plain JSON data: NumPy scalars and arrays as Python numbers and lists,
    and every non-finite float (NaN, +-inf) as ``None`` (JSON ``null``)."""
    if isinstance(o, dict):
        return {str(k) if not isinstance(k, str) else k: strict_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [strict_json(v) for v in o]
    if isinstance(o, (np.ndarray, np.generic)):
        return strict_json(o.tolist())
    if isinstance(o, float):
        return o if np.isfinite(o) else None
    if isinstance(o, (str, int, bool)) or o is None:
        return o
    return strict_json(json_default(o))


def dumps(o, **kwargs) -> str:
    """The one JSON writer of jbeam's outputs: strict JSON (RFC 8259), so any parser
    reads it - a non-finite number is written as ``null`` (``allow_nan=False`` proves
    none is left)."""
    return json.dumps(strict_json(o), allow_nan=False, **kwargs)
