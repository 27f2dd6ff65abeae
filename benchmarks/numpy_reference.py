"""A plain NumPy/SciPy implementation of jbeam's per-design pipeline, for benchmarking.

Written for the benchmark, straightforward and vectorised where NumPy makes that natural
(not a strawman): FE assembly -> scipy.linalg.eigh(K, M) -> modal state space -> ZOH in
closed form per mode (tau, Delta and the Gauss nodes of a sub-interval) -> Gamma_N -> G by
eigenstructure assignment on the placed modes -> regularised least-norm K (QR) -> the
design loss (tip and control energy through scipy.linalg.solve_discrete_lyapunov,
voltage penalty, overlap, stability barrier; with ``timing = "any"`` the phase-averaged
cost of SPEC 16 by Van Loan's ``expm`` and ``solve_continuous_lyapunov``, the voltage
over the arrival phases - ideal impulse, current amplifier only). It follows
jbeam.design.objective.design_loss
(the loss rewritten with Gauss-Legendre tip quadrature, J_ref / t_ref normalisation and
designed / placed mode sets) term by term, including its smooth spectral-radius bound;
the exact max |eig| is reported as ``rho_exact``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sl
from scipy.special import erf

GAUSS_X, GAUSS_W = np.polynomial.legendre.leggauss(5)


def _laminate(beam, f):
    pz, fo = beam["piezo"], beam["foam"]
    t = np.array([beam["t_bottom"], beam["t_core"], beam["t_top"]])
    E = np.array([beam["E_face"], f * pz["E"] + (1 - f) * fo["E"], beam["E_face"]])
    G = np.array([beam["G_face"], f * pz["G"] + (1 - f) * fo["G"], beam["G_face"]])
    rho = np.array([beam["rho_face"], f * pz["rho"] + (1 - f) * fo["rho"], beam["rho_face"]])
    z = np.concatenate([[0.0], np.cumsum(t)]) - t.sum() / 2
    d1, d2, d3 = np.diff(z), np.diff(z**2), np.diff(z**3)
    c, k = beam["width"], beam["kappa"]
    return dict(A11=c * E @ d1, B11=c / 2 * E @ d2, D11=c / 3 * E @ d3, A55=k * c * G @ d1,
                I1=c * rho @ d1, I2=c / 2 * rho @ d2, I3=c / 3 * rho @ d3)


def _element(lam, l):
    g0 = lam["B11"] / lam["A11"]
    eta = (lam["D11"] - lam["B11"] ** 2 / lam["A11"]) / lam["A55"]
    Q = np.array([[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 0, 0, -1, 0, -6 * eta],
                  [1, l, 0, 0, 0, 3 * g0 * l**2], [0, 0, 1, l, l**2, l**3],
                  [0, 0, 0, -1, -2 * l, -6 * eta - 3 * l**2]])
    T = np.linalg.inv(Q)
    D = np.array([[lam["A11"], lam["B11"], 0], [lam["B11"], lam["D11"], 0], [0, 0, lam["A55"]]])
    I = np.array([[lam["I1"], 0, lam["I2"]], [0, lam["I1"], 0], [lam["I2"], 0, lam["I3"]]])
    K = np.zeros((6, 6))
    M = np.zeros((6, 6))
    for xi, wi in zip(GAUSS_X, GAUSS_W):
        x = 0.5 * l * (xi + 1)
        B = np.array([[0, 1, 0, 0, 0, 6 * g0 * x], [0, 0, 0, 0, -2, -6 * x],
                      [0, 0, 0, 0, 0, -6 * eta]]) @ T
        N = np.array([[1, x, 0, 0, 0, 3 * g0 * x**2], [0, 0, 1, x, x**2, x**3],
                      [0, 0, 0, -1, -2 * x, -6 * eta - 3 * x**2]]) @ T
        K += 0.5 * l * wi * B.T @ D @ B
        M += 0.5 * l * wi * N.T @ I @ N
    s = 6 * eta / (l * (l**2 + 12 * eta)) * np.array([0, -2, l, 0, 2, l])
    return K, M, s


def _coverage(centres, lp, L, n_el, smoothing=0.0):
    """Patch coverage of each element (jbeam.model.assembly.patch_coverage, Gaussian-smoothed
    edges when ``smoothing`` > 0)."""
    l = L / n_el
    e0 = np.arange(n_el) * l
    a, b = (centres - lp / 2)[:, None], (centres + lp / 2)[:, None]
    if smoothing == 0.0:
        return np.clip(np.minimum(b, e0 + l) - np.maximum(a, e0), 0, None) / l
    s = np.sqrt(2.0) * smoothing

    def F(t, edge):                              # antiderivative of erf, at (t - edge) / s
        u = (t - edge) / s
        return u * erf(u) + np.exp(-(u**2)) / np.sqrt(np.pi)

    return s / (2 * l) * (F(e0 + l, a) - F(e0, a) - F(e0 + l, b) + F(e0, b))


def _modal_zoh(om, zeta, Bm, t):
    """ZOH of the modal model at times t (q,), in closed form per mode (as
    jbeam.control.discretise.modal_transition: cos/sin, cosh/sinh or a series near critical
    damping). Returns Phi (q, 2r, 2r) and Gamma (q, 2r, m), states (g, gdot)."""
    t = np.asarray(t, float)[:, None]
    sigma = zeta * om
    lam = om**2 * (1.0 - zeta**2)
    x = lam * t**2
    pos, neg = x > 1e-2, x < -1e-2
    small = ~(pos | neg)
    decay = np.exp(-sigma * t)
    kp, kn = np.sqrt(np.where(pos, lam, 1.0)), np.sqrt(np.where(neg, -lam, 1.0))
    slow = np.exp(-np.where(neg, sigma - kn, 0.0) * t)
    fast = np.exp(-np.where(neg, sigma + kn, 0.0) * t)
    xs = np.where(small, x, 0.0)
    c_ser = 1 - xs / 2 + xs**2 / 24 - xs**3 / 720 + xs**4 / 40320
    s_ser = t * (1 - xs / 6 + xs**2 / 120 - xs**3 / 5040 + xs**4 / 362880)
    Ec = np.where(pos, decay * np.cos(kp * t), np.where(neg, 0.5 * (slow + fast), decay * c_ser))
    Es = np.where(pos, decay * np.sin(kp * t) / kp,
                  np.where(neg, 0.5 * (slow - fast) / kn, decay * s_ser))
    qq = Ec + sigma * Es
    r = om.size
    Phi = np.zeros((t.shape[0], 2 * r, 2 * r))
    i = np.arange(r)
    Phi[:, i, i], Phi[:, i, r + i] = qq, Es
    Phi[:, r + i, i], Phi[:, r + i, r + i] = -om**2 * Es, Ec - sigma * Es
    Gam = np.concatenate([((1.0 - qq) / om**2)[:, :, None] * Bm, Es[:, :, None] * Bm], axis=1)
    return Phi, Gam


def _smooth_spectral_radius(M, squarings=14):
    """``||M^(2^j)||_F^(1/2^j)``, j = ``squarings``
    (jbeam.design.objective.smooth_spectral_radius)."""
    A, log_scale = M, 0.0
    for _ in range(squarings):
        nrm = np.linalg.norm(A)
        A = A / nrm
        log_scale = 2.0 * (log_scale + np.log(nrm))
        A = A @ A
    return float(np.exp((log_scale + np.log(np.linalg.norm(A))) / 2.0**squarings))


def _softplus(x):
    return np.logaddexp(0.0, x)


def design_loss(beam, act, sen, frac, ratio, tau, N, w, designed, placed, gain=None):
    """The loss terms of one design (dict), as jbeam.design.objective.design_loss.

    Args:
        beam: :func:`beam_dict`; act, sen: patch centres [m].
        frac: (r,) damping fractions: a designed mode's pole damping is
            ``zeta_open + (1 - zeta_open) frac``.
        ratio: (r,) pole frequency ratios of the designed modes.
        tau: [s]; N: sub-intervals (unpadded); w: :func:`weights_dict`.
        designed, placed: 0-based mode indices (``jbeam.design.objective.default_space``);
            placed modes that are not designed keep their open-loop pole, modes that are
            not placed get zero rows of G.
        gain: (N m, p) a gain K to use instead of the least-norm surrogate (e.g. the
            LMI's).
    """
    frac, ratio = np.asarray(frac, float), np.asarray(ratio, float)
    n_el, L = beam["n_el"], beam["L"]
    l = L / n_el
    lp = beam["lp"]
    sm = beam.get("smoothing", 0.0)
    ca, cs = _coverage(act, lp, L, n_el, sm), _coverage(sen, lp, L, n_el, sm)
    cover = np.minimum(1.0, ca.sum(0) + cs.sum(0))
    n = 3 * (n_el + 1)
    K = np.zeros((n, n))
    M = np.zeros((n, n))
    S = np.zeros((n_el, 6))
    for e in range(n_el):
        Ke, Me, S[e] = _element(_laminate(beam, cover[e]), l)
        K[3 * e:3 * e + 6, 3 * e:3 * e + 6] += Ke
        M[3 * e:3 * e + 6, 3 * e:3 * e + 6] += Me
    K, M = K[3:, 3:], M[3:, 3:]
    e15 = beam["piezo"]["d15"] * beam["piezo"]["G"]

    def vectors(cov, gain):
        V = np.zeros((cov.shape[0], n))
        for e in range(n_el):
            V[:, 3 * e:3 * e + 6] += cov[:, e:e + 1] * gain * S[e]
        return V[:, 3:].T

    H = vectors(ca, beam["kappa"] * beam["width"] * e15 * l)
    P = vectors(cs, beam["Gc"] * e15 * beam["width"] * l)
    lam, Phi = sl.eigh(K, M)
    u_dofs = np.arange(3 * n_el) % 3 == 0
    Mu = np.where(u_dofs[:, None] & u_dofs[None, :], M, 0)
    Mb = np.where(~u_dofs[:, None] & ~u_dofs[None, :], M, 0)
    eu = np.einsum("ik,ij,jk->k", Phi, Mu, Phi)
    eb = np.einsum("ik,ij,jk->k", Phi, Mb, Phi)
    r = len(frac)
    idx = np.argsort(np.arange(3 * n_el) + 3 * n_el * (eu / (eu + eb) > 0.5))[:r]
    tip = 3 * (n_el - 1) + 1
    T = Phi[:, idx] * np.sign(Phi[tip, idx])
    om = np.sqrt(lam[idx])
    c = beam["alpha"] + beam["beta"] * om**2
    B = np.vstack([np.zeros((r, H.shape[1])), T.T @ H])
    C = np.hstack([np.zeros((P.shape[1], r)), P.T @ T])
    E = np.concatenate([np.zeros(r), T[tip]])
    Ctip = np.concatenate([T[tip], np.zeros(r)])
    zeta_o = c / (2 * om)
    Delta = tau / N
    xi, wq = np.polynomial.legendre.leggauss(w["quadrature"])
    tq, wq = Delta * (xi + 1) / 2, Delta * wq / 2
    Pz, Gz = _modal_zoh(om, zeta_o, B[r:], np.concatenate([[tau, Delta], tq]))
    Phi_tau, Ph, Gm = Pz[0], Pz[1], Gz[1]
    blocks = [Gm]
    for _ in range(N - 1):
        blocks.append(Ph @ blocks[-1])
    GN = np.hstack(blocks[::-1])
    # G by eigenstructure assignment on the placed modes' states (default free vectors:
    # each mode's velocity output column); placed-but-not-designed modes keep their
    # open-loop pole (left eigenvector, f = 0); the other modes get zero rows of G
    d = np.asarray(placed, dtype=int)
    moved = np.isin(d, np.asarray(designed, dtype=int))
    states = np.concatenate([d, r + d])
    zo, wd = zeta_o[d], om[d]
    zeta = np.where(moved, zo + (1.0 - zo) * frac[d], zo)
    wz = wd * np.where(moved, ratio[d], 1.0) * tau
    z = np.exp(-zeta * wz + 1j * wz * np.sqrt(1.0 - zeta**2))
    Phi_s, C_s = Phi_tau[np.ix_(states, states)], C[:, states]
    ns = states.size
    Fv = C[:, r + d].astype(complex)
    V = np.zeros((ns, d.size), complex)
    for i in range(d.size):
        if moved[i]:
            v = np.linalg.solve(z[i] * np.eye(ns) - Phi_s.T, C_s.T @ Fv[:, i])
            nv = np.linalg.norm(v)
            V[:, i], Fv[:, i] = v / nv, Fv[:, i] / nv
        else:
            V[i, i] = zo[i] * wd[i] + 1j * wd[i] * np.sqrt(1 - zo[i] ** 2)
            V[d.size + i, i] = 1.0
            Fv[:, i] = 0
    Vf = np.hstack([V, V.conj()])
    Ff = np.hstack([Fv, Fv.conj()])
    G = np.zeros((2 * r, C.shape[0]))
    G[states] = np.linalg.solve(Vf.T, Ff.T).real
    # regularised least-norm K: QR of [Gt; sqrt(mu) I] on row-equilibrated matrices
    s = 1 / np.linalg.norm(GN, axis=1)
    Gt, Gg = s[:, None] * GN, s[:, None] * G
    gn, g = np.linalg.norm(Gt), np.linalg.norm(Gg)
    g = g if g > 0 else 1.0                      # G = 0 gives K = 0, as in jbeam
    Gt, Gg = Gt / gn, Gg / g
    Aaug = np.vstack([Gt, np.sqrt(w["mu"]) * np.eye(Gt.shape[1])])
    baug = np.vstack([Gg, np.zeros((Gt.shape[1], Gg.shape[1]))])
    Qa, Ra = np.linalg.qr(Aaug)
    Kg = sl.solve_triangular(Ra, Qa.T @ baug, lower=False) * (g / gn)
    if gain is not None:
        Kg = np.asarray(gain, dtype=float)
    # closed loop; per-period costs with a Gauss-Legendre rule on every sub-interval
    Mcl = Phi_tau + GN @ Kg @ C
    rho = _smooth_spectral_radius(Mcl)
    m_, p_ = B.shape[1], C.shape[0]
    Kl = Kg.reshape(N, m_, p_)
    a_q, g_q = Ctip @ Pz[2:], Ctip @ Gz[2:]                          # (q, n), (q, m)
    W = np.zeros((2 * r, 2 * r))
    Wu = np.zeros((2 * r, 2 * r))
    Tm = np.eye(2 * r)
    for li in range(N):
        KC = Kl[li] @ C
        Hq = a_q @ Tm + g_q @ KC
        W += (Hq.T * wq) @ Hq
        Wu += Delta * KC.T @ KC
        Tm = Ph @ Tm + Gm @ KC
    x0 = E * w["r0"]
    stable = rho < 1.0
    M_safe = Mcl if stable else 0.5 * Mcl / rho
    Ptip = sl.solve_discrete_lyapunov(M_safe.T, W)
    Pu = sl.solve_discrete_lyapunov(M_safe.T, Wu)
    if w.get("timing", "sample") == "any":
        # the tap lands uniformly over the output period (SPEC 16): Van Loan integrals
        # by scipy's expm, the open-loop Gramian by scipy's continuous Lyapunov solver
        n2 = 2 * r
        A = np.block([[np.zeros((r, r)), np.eye(r)], [-np.diag(om**2), -np.diag(c)]])
        W_o = sl.solve_continuous_lyapunov(A.T, -np.outer(Ctip, Ctip))
        F = sl.expm(np.block([[-A, np.outer(x0, x0)], [np.zeros((n2, n2)), A.T]]) * tau)
        Xbar = F[n2:, n2:].T @ F[:n2, n2:] / tau
        J_tip = x0 @ W_o @ x0 + np.sum((Ptip - W_o) * Xbar)
        J_u = np.sum(Pu * Xbar)
        lam_a, V_a = np.linalg.eig(A)                 # e^{A theta} x0 for every phase
        c_a = np.linalg.solve(V_a, x0)
        th = tau * np.arange(w["phases"]) / w["phases"]
        starts = list(((V_a[None] * np.exp(np.outer(th, lam_a))[:, None, :]) @ c_a).real)
    else:
        J_tip, J_u = x0 @ Ptip @ x0, x0 @ Pu @ x0
        starts = [x0]
    X = np.stack(starts).T                                       # (n, phases)
    xs = [X]
    for _ in range(w["voltage_periods"] - 1):
        xs.append(Mcl @ xs[-1])
    u = np.stack([np.einsum("lmp,pk->klm", Kl, C @ x) for x in xs])
    V_lim = w["V"]
    volt = np.sum(np.maximum(np.abs(u) / (w["margin"] * V_lim) - 1, 0) ** 2)
    allc = np.concatenate([act, sen])
    dist = np.abs(allc[:, None] - allc[None, :])
    o = np.maximum(lp - dist, 0) / lp
    overlap = np.sum(np.triu(o, 1) ** 2)
    sh = w["rho_sharpness"]
    barrier = _softplus(sh * (rho - w["rho_max"])) / sh
    terms = {"tip": J_tip / w["tip_ref"],
             "effort": w["effort"] * J_u / (V_lim**2 * w["effort_time"]),
             "voltage": w["voltage"] * volt, "overlap": w["overlap"] * overlap,
             "barrier": w["rho_weight"] * barrier, "rho": rho,
             "rho_exact": float(np.max(np.abs(np.linalg.eigvals(Mcl)))),
             "peak_u": float(np.max(np.abs(u)))}
    terms["quadratic"] = terms["tip"] + terms["effort"]
    terms["loss"] = (terms["quadratic"] + terms["voltage"] + terms["overlap"]
                     + terms["barrier"] if stable
                     else 1e3 + terms["barrier"] + terms["overlap"])
    return terms


def beam_dict(config):
    """The plain-dict beam description used above, from a jbeam Config."""
    b = config.beam
    f = float
    return {"n_el": b.n_elements, "L": f(b.length), "width": f(b.width),
            "kappa": f(b.shear_correction), "t_bottom": f(b.bottom_face.thickness),
            "t_top": f(b.top_face.thickness), "t_core": f(b.core_thickness),
            "E_face": f(b.bottom_face.material.youngs_modulus),
            "G_face": f(b.bottom_face.material.shear_modulus),
            "rho_face": f(b.bottom_face.material.density),
            "piezo": {"E": f(b.piezo.youngs_modulus), "G": f(b.piezo.shear_modulus),
                      "rho": f(b.piezo.density), "d15": f(b.piezo.d15)},
            "foam": {"E": f(b.foam.youngs_modulus), "G": f(b.foam.shear_modulus),
                     "rho": f(b.foam.density)},
            "lp": f(config.patches.length), "smoothing": f(config.patches.smoothing),
            "Gc": f(config.signal_gain),
            "alpha": f(config.rayleigh_alpha), "beta": f(config.rayleigh_beta)}


def weights_dict(w):
    """The plain-dict loss weights used above, from a jbeam LossWeights."""
    f = float
    return {"r0": f(w.r0), "V": f(w.voltage_limit), "effort": f(w.effort_weight),
            "effort_time": f(w.effort_time), "voltage": f(w.voltage_weight),
            "margin": f(w.voltage_margin), "overlap": f(w.overlap_weight),
            "rho_weight": f(w.rho_weight), "rho_max": f(w.rho_max),
            "rho_sharpness": f(w.rho_sharpness), "tip_ref": f(w.tip_reference),
            "quadrature": int(w.quadrature), "voltage_periods": int(w.voltage_periods),
            "mu": f(w.mu), "timing": w.timing, "phases": int(w.phases)}
