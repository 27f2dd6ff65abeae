"""A plain NumPy/SciPy implementation of jbeam's per-design pipeline, for benchmarking.

Written for the benchmark, straightforward and vectorised where NumPy makes that natural
(not a strawman): FE assembly -> scipy.linalg.eigh(K, M) -> modal state space -> ZOH with
scipy.linalg.expm -> Gamma_N -> parametric G -> regularised least-norm K -> the design
loss through scipy.linalg.solve_discrete_lyapunov. It follows jbeam.objective term by
term, except that the spectral radius is the exact max |eig| (jbeam uses a smooth bound).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sl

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


def _coverage(centres, lp, L, n_el):
    l = L / n_el
    e0 = np.arange(n_el) * l
    a, b = (centres - lp / 2)[:, None], (centres + lp / 2)[:, None]
    return np.clip(np.minimum(b, e0 + l) - np.maximum(a, e0), 0, None) / l


def _zoh(A, B, h):
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    F = sl.expm(aug * h)
    return F[:n, :n], F[:n, n:]


def design_loss(beam, act, sen, zeta_t, tau, N, w):
    """The loss terms of one design (dict), as jbeam.objective.design_loss."""
    n_el, L = beam["n_el"], beam["L"]
    l = L / n_el
    lp = beam["lp"]
    ca, cs = _coverage(act, lp, L, n_el), _coverage(sen, lp, L, n_el)
    frac = np.minimum(1.0, ca.sum(0) + cs.sum(0))
    n = 3 * (n_el + 1)
    K = np.zeros((n, n))
    M = np.zeros((n, n))
    S = np.zeros((n_el, 6))
    for e in range(n_el):
        Ke, Me, S[e] = _element(_laminate(beam, frac[e]), l)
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
    r = len(zeta_t)
    idx = np.argsort(np.arange(3 * n_el) + 3 * n_el * (eu / (eu + eb) > 0.5))[:r]
    tip = 3 * (n_el - 1) + 1
    T = Phi[:, idx] * np.sign(Phi[tip, idx])
    om = np.sqrt(lam[idx])
    c = beam["alpha"] + beam["beta"] * om**2
    A = np.block([[np.zeros((r, r)), np.eye(r)], [-np.diag(om**2), -np.diag(c)]])
    B = np.vstack([np.zeros((r, H.shape[1])), T.T @ H])
    C = np.hstack([np.zeros((P.shape[1], r)), P.T @ T])
    E = np.concatenate([np.zeros(r), T[tip]])
    Ctip = np.concatenate([T[tip], np.zeros(r)])
    zeta_o = c / (2 * om)
    Phi_tau, _ = _zoh(A, B, tau)
    Ph, Gm = _zoh(A, B, tau / N)
    blocks = [Gm]
    for _ in range(N - 1):
        blocks.append(Ph @ blocks[-1])
    GN = np.hstack(blocks[::-1])
    # parametric G (default free vectors; modes already damped keep their pole)
    zeta = np.maximum(zeta_t, zeta_o)
    z = np.exp((-zeta * om + 1j * om * np.sqrt(1 - zeta**2)) * tau)
    keep = zeta_t <= zeta_o
    Fv = C[:, r:2 * r].astype(complex)
    V = np.zeros((2 * r, r), complex)
    for i in range(r):
        if keep[i]:
            V[i, i] = zeta_o[i] * om[i] + 1j * om[i] * np.sqrt(1 - zeta_o[i] ** 2)
            V[r + i, i] = 1.0
            Fv[:, i] = 0
        else:
            V[:, i] = np.linalg.solve(z[i] * np.eye(2 * r) - Phi_tau.T, C.T @ Fv[:, i])
    Vf = np.hstack([V, V.conj()])
    Ff = np.hstack([Fv, Fv.conj()])
    G = np.linalg.solve(Vf.T, Ff.T).real
    # regularised least-norm K on row-equilibrated matrices
    s = 1 / np.linalg.norm(GN, axis=1)
    Gt, Gg = s[:, None] * GN, s[:, None] * G
    gn, g = np.linalg.norm(Gt), np.linalg.norm(Gg)
    g = g if g > 0 else 1.0                      # G = 0 gives K = 0, as in jbeam
    Gt, Gg = Gt / gn, Gg / g
    Aaug = np.vstack([Gt, np.sqrt(w["mu"]) * np.eye(Gt.shape[1])])
    baug = np.vstack([Gg, np.zeros((Gt.shape[1], Gg.shape[1]))])
    Kg = np.linalg.lstsq(Aaug, baug, rcond=None)[0] * (g / gn)
    # closed loop and loss
    Mcl = Phi_tau + GN @ Kg @ C
    rho = np.max(np.abs(np.linalg.eigvals(Mcl)))
    m_, p_ = B.shape[1], C.shape[0]
    Kl = Kg.reshape(N, m_, p_)
    sub = w["substeps"]
    delta = tau / (N * sub)
    Pd, Gd = _zoh(A, B, delta)
    Q = np.outer(Ctip, Ctip)
    W = np.zeros((2 * r, 2 * r))
    Tm = np.eye(2 * r)
    for li in range(N):
        KC = Kl[li] @ C
        Tq, Gq = Tm, np.zeros_like(Gd)
        for _ in range(sub):
            X = Tq + Gq @ KC
            W += X.T @ Q @ X
            Tq, Gq = Pd @ Tq, Pd @ Gq + Gd
        Tm = Ph @ Tm + Gm @ KC
    W *= delta
    Wu = tau / N * C.T @ Kg.T @ Kg @ C
    x0 = E * w["r0"]
    Ptip = sl.solve_discrete_lyapunov(Mcl.T, W)
    Pu = sl.solve_discrete_lyapunov(Mcl.T, Wu)
    J_tip, J_u = x0 @ Ptip @ x0, x0 @ Pu @ x0
    xs = [x0]
    for _ in range(w["voltage_periods"] - 1):
        xs.append(Mcl @ xs[-1])
    u = np.stack([Kl @ (C @ x) for x in xs])
    volt = np.mean(np.maximum(np.abs(u) / w["V"] - 1, 0) ** 2)
    allc = np.concatenate([act, sen])
    d = np.abs(allc[:, None] - allc[None, :])
    o = np.maximum(lp - d, 0) / lp
    overlap = np.sum(np.triu(o, 1) ** 2)
    terms = {"tip": J_tip / w["tip_ref"], "effort": w["effort"] * J_u / (w["V"] ** 2 * tau),
             "voltage": w["voltage"] * volt, "overlap": w["overlap"] * overlap, "rho": rho}
    terms["loss"] = terms["tip"] + terms["effort"] + terms["voltage"] + terms["overlap"]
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
            "lp": f(config.patches.length), "Gc": f(config.signal_gain),
            "alpha": f(config.rayleigh_alpha), "beta": f(config.rayleigh_beta)}


def weights_dict(w):
    f = float
    return {"r0": f(w.r0), "V": f(w.voltage_limit), "effort": f(w.effort_weight),
            "voltage": f(w.voltage_weight), "overlap": f(w.overlap_weight),
            "tip_ref": f(w.tip_reference),
            # jbeam.objective has dropped the time grid for closed forms; the reference
            # keeps its 2-substep grid where the weights no longer name one
            "substeps": getattr(w, "substeps", 2),
            "voltage_periods": w.voltage_periods, "mu": w.mu}
