"""The two named configurations: the paper's (:func:`paper_config`, for the reproduction)
and jbeam's default design problem (:func:`default_config`, what an empty file gives).
"""

from __future__ import annotations

from jbeam.config.build import Config
from jbeam.config.parse import config_from_dict

__all__ = ["paper_config", "default_config"]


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
