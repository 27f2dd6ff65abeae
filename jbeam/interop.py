"""python-control ``StateSpace`` objects of the plant and of the tau-rate POF loop.

python-control is an optional extra (``pip install 'jbeam[interop]'``); it is imported
only when a function here is called.

Conventions (SPEC §7, §8): the modal state is ``x = (g, gdot)``; the plant's inputs are
the actuator voltages ``u`` [V] (m) and a transverse tip force ``f`` [N]; its outputs the
sensor voltages ``y`` [V] (p) and the tip displacement ``w_tip`` [m]. A tip impulse
``r0`` [N s] is the initial state ``x(0+) = E r0``. The POF law holds
``u = K_l y(k tau) + v_l`` on sub-interval ``l`` of period ``k`` (``K = [K_0; ...;
K_{N-1}]``, N m x p, V/V), so at the sampling instants

    x_{k+1} = (Phi_tau + Gamma_N K C) x_k + Gamma_N v_k,

with ``v_k = [v_0; ...; v_{N-1}]`` (N m) an external, lifted voltage input (zero for the
loop as designed).
"""

from __future__ import annotations

import numpy as np

from jbeam.discretise import sampled_systems
from jbeam.statespace import StateSpace

__all__ = ["plant_statespace", "closed_loop_statespace", "design_closed_loop"]


def _control():
    try:
        import control
    except ImportError:
        raise ImportError("jbeam.interop needs python-control: pip install 'jbeam[interop]' "
                          "(or pip install 'control>=0.10')") from None
    return control


def _names(ss: StateSpace):
    m, p = ss.B.shape[1], ss.C.shape[0]
    r = ss.A.shape[0] // 2
    states = [f"g{i + 1}" for i in range(r)] + [f"gdot{i + 1}" for i in range(r)]
    outputs = [f"y{i + 1}" for i in range(p)] + ["w_tip"]
    return m, p, states, outputs


def plant_statespace(ss: StateSpace):
    """The continuous modal plant as a python-control ``StateSpace``.

    Args:
        ss: jbeam modal state space (A: (n, n) [1/s, 1/s^2]; B: (n, m); C: (p, n);
            D: (p, m); E: (n, 1) per N; C_tip: (1, n) m).

    Returns:
        ``control.StateSpace`` with inputs ``u1..um`` [V], ``f_tip`` [N] and outputs
        ``y1..yp`` [V], ``w_tip`` [m]: ``B = [B, E]``, ``C = [C; C_tip]``,
        ``D = [[D, 0], [0, 0]]``.
    """
    control = _control()
    m, p, states, outputs = _names(ss)
    A = np.asarray(ss.A, float)
    B = np.hstack([np.asarray(ss.B, float), np.asarray(ss.E, float)])
    C = np.vstack([np.asarray(ss.C, float), np.asarray(ss.C_tip, float)])
    D = np.zeros((p + 1, m + 1))
    D[:p, :m] = np.asarray(ss.D, float)
    return control.ss(A, B, C, D, states=states, outputs=outputs,
                      inputs=[f"u{j + 1}" for j in range(m)] + ["f_tip"], name="jbeam_plant")


def closed_loop_statespace(ss: StateSpace, K, tau: float, N: int):
    """The POF loop at the sampling instants as a discrete python-control ``StateSpace``.

    Args:
        ss: modal state space of the plant the loop is closed around (reduced or full order).
        K: (N m, p) POF gain [V/V], block l applied on sub-interval l.
        tau: output-sampling interval [s] (the system's ``dt``); N: sub-intervals.

    Returns:
        ``control.StateSpace`` with ``dt = tau``: ``A = Phi_tau + Gamma_N K C``,
        ``B = Gamma_N`` (inputs ``v{l}_{j}``: the lifted extra voltage of actuator j on
        sub-interval l, V), ``C = [C; C_tip]`` (outputs ``y1..yp`` [V], ``w_tip`` [m] at
        ``t = k tau``), ``D = 0``. An impulse ``r0`` is ``X0 = E r0``.
    """
    control = _control()
    m, p, states, outputs = _names(ss)
    sy = sampled_systems(ss.A, ss.B, tau, N)
    K = np.asarray(K, float)
    if K.shape != (N * m, p):
        raise ValueError(f"K has shape {K.shape}; expected (N m, p) = ({N * m}, {p})")
    Gamma_N = np.asarray(sy.Gamma_N, float)
    A = np.asarray(sy.Phi_tau, float) + Gamma_N @ K @ np.asarray(ss.C, float)
    C = np.vstack([np.asarray(ss.C, float), np.asarray(ss.C_tip, float)])
    return control.ss(A, Gamma_N, C, np.zeros((p + 1, N * m)), float(tau), states=states,
                      outputs=outputs,
                      inputs=[f"v{l}_{j + 1}" for l in range(N) for j in range(m)],
                      name="jbeam_pof_loop")


def design_closed_loop(design):
    """:func:`closed_loop_statespace` of a :class:`jbeam.design.PofDesign`."""
    return closed_loop_statespace(design.ss, design.K, design.tau, design.N)
