"""The controller on disk: ``controller.json``, ``plant.npz`` and a loadable ``best.toml``.

``controller.json`` (SPEC §14) is the certified gain in a form other tools can load::

    {"format": "jbeam-pof-controller", "version": 1,
     "layout": {"actuator_centres_m", "sensor_centres_m", "patch_length_m",
                "actuators", "sensors" (element numbers where patches are elements)},
     "tau_s", "Delta_s", "N",
     "K_blocks_V_per_V": N x m x p   (block l applied on sub-interval l),
     "G": n x p, "poles": [[re, im], ...] (discrete, at tau),
     "units", "conventions", "certificate": {...}}

Law: the outputs are sampled at ``t = k tau``; on ``[k tau + l Delta, k tau + (l+1) Delta)``
the actuators hold ``u = K_l y(k tau)``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jbeam.design.certify import CertifiedDesign

__all__ = ["controller_dict", "write_controller", "write_plant", "load_controller", "json_default",
           "strict_json", "dumps"]

CONVENTIONS = {
    "law": "y sampled at t = k tau; u(t) = K_blocks[l] @ y(k tau) for t in "
           "[k tau + l Delta, k tau + (l + 1) Delta), l = 0..N-1",
    "state": "modal x = (g, gdot), mass-normalised bending modes, tip transverse component "
             "of each mode positive",
    "signs": "positive actuator voltage induces positive shear strain (theta + w' > 0); "
             "sensor voltage y = Gc dq/dt of the shear-mode patch charge; tip load along +w",
    "numbering": "elements 1..n_el from the clamp; x in m from the clamp",
}

UNITS = {"K_blocks_V_per_V": "V/V", "G": "state units per V", "tau_s": "s", "Delta_s": "s",
         "centres": "m", "voltage": "V", "impulse": "N s"}


def controller_dict(cd: CertifiedDesign) -> dict:
    """The ``controller.json`` content of a certified design (see the module docstring)."""
    if cd.K is None:
        raise ValueError("no gain to export: the design step failed")
    cfg = cd.config
    m, p = cd.design.ss.B.shape[1], cd.design.ss.C.shape[0]
    N, tau = int(cfg.control.N), float(cfg.control.tau)
    act = np.atleast_1d(np.asarray(cfg.patches.actuator_centres, dtype=float))
    sen = np.atleast_1d(np.asarray(cfg.patches.sensor_centres, dtype=float))
    l = float(cfg.beam.length) / cfg.beam.n_elements
    layout = {"actuator_centres_m": act.tolist(), "sensor_centres_m": sen.tolist(),
              "patch_length_m": float(cfg.patches.length),
              "beam_length_m": float(cfg.beam.length), "n_elements": cfg.beam.n_elements}
    if abs(float(cfg.patches.length) - l) <= 1e-9 * l:
        k = np.concatenate([act, sen]) / l + 0.5
        if np.all(np.abs(k - np.round(k)) < 1e-6):
            layout["actuators"] = [int(v) for v in np.round(act / l + 0.5)]
            layout["sensors"] = [int(v) for v in np.round(sen / l + 0.5)]
    return {
        "format": "jbeam-pof-controller", "version": 1, "layout": layout,
        "tau_s": tau, "Delta_s": tau / N, "N": N, "m_actuators": m, "p_sensors": p,
        "K_blocks_V_per_V": np.asarray(cd.K).reshape(N, m, p).tolist(),
        "G": np.asarray(cd.design.G).tolist(),
        "poles": [[float(z.real), float(z.imag)] for z in np.asarray(cd.design.poles)],
        "target_damping": np.asarray(cfg.control.target_damping, dtype=float).tolist(),
        "frequency_ratio": np.asarray(cfg.frequency_ratio, dtype=float).tolist(),
        "gain": cd.gain, "units": UNITS, "conventions": CONVENTIONS,
        "certificate": cd.summary(),
    }


def write_controller(cd: CertifiedDesign, path: str | Path) -> Path:
    """Write ``controller.json``."""
    path = Path(path)
    path.write_text(dumps(controller_dict(cd), indent=1))
    return path


def write_plant(cd: CertifiedDesign, path: str | Path) -> Path:
    """Write ``plant.npz``: A, B, C, D, E (continuous modal model), Phi_tau, Gamma_tau,
    Phi_Delta, Gamma_Delta, Gamma_N (sampled), omega [rad/s], zeta."""
    d = cd.design
    sy = d.systems
    np.savez(Path(path), A=np.asarray(d.ss.A), B=np.asarray(d.ss.B), C=np.asarray(d.ss.C),
             D=np.asarray(d.ss.D), E=np.asarray(d.ss.E), C_tip=np.asarray(d.ss.C_tip),
             Phi_tau=np.asarray(sy.Phi_tau), Gamma_tau=np.asarray(sy.Gamma_tau),
             Phi_Delta=np.asarray(sy.Phi), Gamma_Delta=np.asarray(sy.Gamma),
             Gamma_N=np.asarray(sy.Gamma_N), omega=np.asarray(d.ss.omega),
             zeta=np.asarray(d.ss.zeta), tau=d.tau, N=d.N)
    return Path(path)


def load_controller(path: str | Path) -> dict:
    """Read ``controller.json``; ``K_blocks_V_per_V`` and ``G`` as arrays."""
    data = json.loads(Path(path).read_text())
    if data.get("format") != "jbeam-pof-controller":
        raise ValueError(f"{path}: not a jbeam controller file")
    data["K_blocks_V_per_V"] = np.asarray(data["K_blocks_V_per_V"], dtype=float)
    data["G"] = np.asarray(data["G"], dtype=float)
    return data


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
