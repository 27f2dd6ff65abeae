"""The upper pipeline against references written here, in NumPy/SciPy only.

None of the references calls jbeam's sampling, quadrature or Lyapunov code; they take
the plant matrices (A, B, C, E, C_tip: tested against SciPy and analytic beams in the
model's own test files) and nothing else from jbeam:

* the tap's state by one ``scipy.linalg.expm`` of the beam driven by the half sine
  (the half sine is the output of an undamped oscillator, so the pair is linear);
* ZOH sampling by ``expm`` of ``[[A, B], [0, 0]]``; the tip energy of a sub-interval
  with a held input exactly, from the continuous Gramian
  (``scipy.linalg.solve_continuous_lyapunov``; cross-checked with Van Loan's
  exponential on the reduced model);
* the arrival time of the tap by a composite Gauss-Legendre rule over theta in
  [0, tau) with the state at the first sample from ``expm(A theta)`` - a simulation of
  many arrival times - and the closed loop's infinite-horizon cost from
  ``scipy.linalg.solve_discrete_lyapunov`` (and a plain forward iteration of the
  state covariance on the full-order model), itself checked against a stepped
  simulation of the multirate loop for one arrival time;
* the brute force: ``scipy.optimize.minimize`` on K for every layout of a small mesh,
  on that NumPy cost.
"""

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from scipy.optimize import minimize

from jbeam.config import config_from_dict, default_config
from jbeam.design.gains import solve_gains
from jbeam.design.loop import check_loop
from jbeam.design.objective import calibrated_weights, gain_loss
from jbeam.model.statespace import build_state_space, full_order_state_space

# --- the NumPy/SciPy reference -----------------------------------------------------------

def _zoh(A, B, t):
    n, m = B.shape
    F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * t)
    return F[:n, :n], F[:n, n:]


def _half_sine_state(A, e, r0, T):
    """x(T) of x' = A x + e f(t), x(0) = 0, f = (pi r0 / 2T) sin(pi t / T) on [0, T]
    (e r0 for T = 0): f is the first state of the oscillator f'' = -(pi/T)^2 f with
    f(0) = 0, f'(0) = pi^2 r0 / 2T^2, so one expm of the coupled system gives x(T)."""
    if T == 0:
        return e * r0
    n, nu = A.shape[0], np.pi / T
    Z = np.zeros((n + 2, n + 2))
    Z[:n, :n], Z[:n, n] = A, e
    Z[n, n + 1], Z[n + 1, n] = 1.0, -nu**2
    z0 = np.zeros(n + 2)
    z0[n + 1] = nu**2 * r0 / 2
    return (sl.expm(Z * T) @ z0)[:n]


def _dlyap(M, W):
    """P = M^T P M + W by scipy.linalg.solve_discrete_lyapunov in the coordinates that
    balance M (scipy.linalg.matrix_balance: M = T B T^-1), where the state's
    components (modal displacements and velocities, omega apart) are of one size."""
    Bm, T = sl.matrix_balance(M, permute=False)
    Ps = sl.solve_discrete_lyapunov(Bm.T, T.T @ W @ T)
    Ti = np.linalg.inv(T)
    P = Ti.T @ Ps @ Ti
    return 0.5 * (P + P.T)


class Reference:
    """The sampled-data cost of SPEC §16 for one plant, in NumPy/SciPy.

    ``J(theta)`` = tip energy of the open loop from the tap's end to the first sample,
    ``theta`` later, plus the loop's infinite-horizon cost from the state there;
    ``Jbar`` = its mean over theta uniform in [0, tau) (``panels`` x 8 Gauss nodes).
    """

    def __init__(self, ss, tau, N, r0, duration, *, panels=16):
        self.A, self.B, self.C = (np.asarray(a, float) for a in (ss.A, ss.B, ss.C))
        self.c = np.asarray(ss.C_tip, float)[0]
        self.tau, self.N = tau, N
        n, m = self.B.shape
        self.x_d = _half_sine_state(self.A, np.asarray(ss.E, float)[:, 0], r0, duration)
        # open-loop tip Gramian: A^T Wo + Wo A + c c^T = 0
        Wo = sl.solve_continuous_lyapunov(self.A.T, -np.outer(self.c, self.c))
        self.Wo = 0.5 * (Wo + Wo.T)
        self.J_open = float(self.x_d @ self.Wo @ self.x_d)
        self.J_ref = self.J_open          # the tip energy's normalisation
        D = tau / N
        self.Phi, self.Gam = _zoh(self.A, self.B, D)
        self.G_tip = self._interval_gram(D)
        # arrival phases: the state at the first sample, theta after the tap's end
        xi, wq = np.polynomial.legendre.leggauss(8)
        self.theta = np.concatenate([tau / panels * (k + (xi + 1) / 2)
                                     for k in range(panels)])
        self.w = np.tile(wq / 2 / panels, panels)                  # weights of the mean
        self.x_theta = np.array([sl.expm(self.A * t) @ self.x_d for t in self.theta])
        self.Xbar = np.einsum("j,ja,jb->ab", self.w, self.x_theta, self.x_theta)
        # tip energy before the first sample: x_d^T Wo x_d - x(theta)^T Wo x(theta)
        self.pre = self.J_open - float(np.sum(self.Wo * self.Xbar))

    def _interval_gram(self, t):
        """(n+m, n+m) Q with int_0^t w_tip^2 ds = [x; u]^T Q [x; u] for a held u.

        x(s) = e^{As} z - b with z = x + A^-1 B u, b = A^-1 B u (A is invertible: the
        beam is clamped and damped), so the integral is z^T (Wo - e^{A^T t} Wo e^{At}) z
        - 2 (c b) c A^-1 (e^{At} - I) z + t (c b)^2: no e^{-At} anywhere."""
        A, B, c, Wo = self.A, self.B, self.c, self.Wo
        n, m = B.shape
        AiB = np.linalg.solve(A, B)
        Lz = np.hstack([np.eye(n), AiB])
        rb = c @ np.hstack([np.zeros((n, n)), AiB])
        E = sl.expm(A * t)
        r1 = c @ np.linalg.solve(A, E - np.eye(n)) @ Lz
        Q = Lz.T @ (Wo - E.T @ Wo @ E) @ Lz - np.outer(rb, r1) - np.outer(r1, rb) \
            + t * np.outer(rb, rb)
        return 0.5 * (Q + Q.T)

    def van_loan_gram(self, t):
        """The same Q by Van Loan's exponential of the held-input system (reduced
        models only: it forms e^{-Z^T t})."""
        n, m = self.B.shape
        Z = np.block([[self.A, self.B], [np.zeros((m, n + m))]])
        ct = np.concatenate([self.c, np.zeros(m)])
        k = n + m
        F = sl.expm(np.block([[-Z.T, np.outer(ct, ct)], [np.zeros((k, k)), Z]]) * t)
        return F[k:, k:].T @ F[:k, k:]

    def loop(self, K):
        """``M`` (the loop at the sampling instants) and the per-period cost matrices
        ``W_tip`` [m^2 s], ``W_u`` [V^2 s] of the state at a sample, for K (N m, p)."""
        n, m = self.B.shape
        D = self.tau / self.N
        T = np.eye(n)
        W_tip, W_u = np.zeros((n, n)), np.zeros((n, n))
        for Kl in np.asarray(K, float).reshape(self.N, m, -1):
            KC = Kl @ self.C
            V = np.vstack([T, KC])
            W_tip += V.T @ self.G_tip @ V
            W_u += D * KC.T @ KC
            T = self.Phi @ T + self.Gam @ KC
        return T, W_tip, W_u

    def cost(self, K, *, iterate=False):
        """(Jbar_tip [m^2 s], Jbar_u [V^2 s], rho) of gain K; inf if the loop is
        unstable. ``iterate``: sum the state covariance forward period by period
        instead of SciPy's discrete Lyapunov solver."""
        M, W_tip, W_u = self.loop(K)
        rho = max(abs(np.linalg.eigvals(M)))
        if not rho < 1:
            return np.inf, np.inf, rho
        if iterate:
            Y, Jt, Ju = self.Xbar.copy(), 0.0, 0.0
            for _ in range(200_000):
                dt, du = np.sum(W_tip * Y), np.sum(W_u * Y)
                Jt, Ju = Jt + dt, Ju + du
                if dt <= 1e-17 * Jt and du <= 1e-17 * max(Ju, 1e-300):
                    break
                Y = M @ Y @ M.T
            return self.pre + Jt, Ju, rho
        P_tip, P_u = _dlyap(M, W_tip), _dlyap(M, W_u)
        return (self.pre + float(np.sum(P_tip * self.Xbar)),
                float(np.sum(P_u * self.Xbar)), rho)

    def quadratic(self, K, weights, **kw):
        """tip / J_ref + effort, the quadratic part of jbeam's cost (J_ref: this
        reference's own open-loop tip energy unless set)."""
        Jt, Ju, _ = self.cost(K, **kw)
        V = float(weights.voltage_limit)
        return Jt / self.J_ref + float(weights.effort_weight) * Ju / (
            V**2 * float(weights.effort_time))

    def simulated(self, K, theta, periods):
        """(tip, effort) energies for one arrival time by stepping the multirate loop:
        the open loop for theta, then ``periods`` periods of held inputs."""
        n, m = self.B.shape
        D = self.tau / self.N
        x = sl.expm(self.A * theta) @ self.x_d
        Jt = self.J_open - float(x @ self.Wo @ x)
        Ju = 0.0
        Kl = np.asarray(K, float).reshape(self.N, m, -1)
        for _ in range(periods):
            y = self.C @ x
            for l in range(self.N):
                u = Kl[l] @ y
                v = np.concatenate([x, u])
                Jt += float(v @ self.G_tip @ v)
                Ju += float(u @ u) * D
                x = self.Phi @ x + self.Gam @ u
        return Jt, Ju


# --- (a) the phase-averaged cost and its certificate on the default configuration ---------

TAU, N = 0.004, 10


@pytest.fixture(scope="module")
def deployed():
    """jbeam's default configuration (0.5 ms half-sine tap, charge amplifier) at its
    default layout, tau = 4 ms, N = 10, its reference, and a stabilising gain of the
    deployed gain's size: random blocks of 0.5 in the units where 1 puts the voltage
    limit on an actuator at the worst first sample (the gain solver's answers are of
    that size; a random gain costs no compilation and is no easier for the cost)."""
    cfg = default_config()
    ss = build_state_space(cfg)
    w = calibrated_weights(cfg)
    ref = Reference(ss, TAU, N, float(w.r0), float(w.tap_duration))
    scale = float(w.voltage_limit) / np.abs(ref.x_theta @ ref.C.T).max(axis=0)
    K = 0.5 * np.random.default_rng(7).standard_normal((N * 2, 2)) * scale[None, :]
    return cfg, ss, w, ref, K


def test_reference_is_converged_and_agrees_with_a_stepped_simulation(deployed):
    """The reference's own checks: the held-input tip Gram matrix equals Van Loan's, the
    phase rule is converged (16 against 8 panels), and for two arrival times the
    Lyapunov value equals the stepped multirate loop summed over 600 periods."""
    cfg, ss, w, ref, K = deployed
    G = ref.van_loan_gram(TAU / N)
    assert np.abs(ref.G_tip - G).max() <= 1e-9 * np.abs(G).max()
    coarse = Reference(ss, TAU, N, float(w.r0), float(w.tap_duration), panels=8)
    a, b = ref.cost(K), coarse.cost(K)
    assert a[0] == pytest.approx(b[0], rel=1e-10) and a[1] == pytest.approx(b[1], rel=1e-10)
    assert a[2] < 0.99                      # the loop is stable, with margin
    M, W_tip, W_u = ref.loop(K)
    P_tip, P_u = _dlyap(M, W_tip), _dlyap(M, W_u)
    for j in (0, 77):
        t = ref.theta[j]
        x = ref.x_theta[j]
        Jt, Ju = ref.simulated(K, t, 600)
        assert Jt == pytest.approx(ref.J_open - x @ ref.Wo @ x + x @ P_tip @ x, rel=1e-9)
        assert Ju == pytest.approx(x @ P_u @ x, rel=1e-9)


def test_phase_averaged_cost_and_certificate_against_the_reference(deployed):
    """J-bar of jbeam's traced cost (gain_loss: closed-form modal sampling, Gauss rule on
    the tip, modal Lyapunov Gramians, Kronecker Lyapunov solve) and certification's exact
    value and verified bound (check_loop) against the NumPy/SciPy reference, for a gain
    of the deployed size on the default configuration. Tolerances: the reference's own
    convergence is 1e-10 (previous test); jbeam's 8-node Gauss rule on a 0.4 ms
    sub-interval is exact to ~1e-12 for modes below 2 kHz; 1e-7 leaves room for the
    Lyapunov solves' round-off at rho ~ 0.9 and nothing for a wrong term."""
    cfg, ss, w, ref, K = deployed
    Jt, Ju, rho = ref.cost(K)
    assert float(w.tip_reference) == pytest.approx(ref.J_open, rel=1e-9)
    _, aux = gain_loss(ss, K, TAU, N, w)
    assert float(aux["J_tip"]) == pytest.approx(Jt, rel=1e-7)
    assert float(aux["J_u"]) == pytest.approx(Ju, rel=1e-7)
    q = ref.quadratic(K, w)
    assert float(aux["quadratic"]) == pytest.approx(q, rel=1e-7)
    assert 0.0 < q < 10.0 and abs(q - 1.0) > 1e-3          # not the open loop's 1
    # certification follows a tap of finite duration through the loop (SPEC §17, held
    # against its own reference below); for an ideal tap no sample falls inside it and
    # its exact value and bound are §16's, this reference's
    w0 = dataclasses.replace(w, tap_duration=0.0)
    ref0 = Reference(ss, TAU, N, float(w.r0), 0.0)
    ref0.J_ref = float(w.tip_reference)
    q0 = ref0.quadratic(K, w0)
    chk = check_loop(ss, TAU, N, K, w0)
    assert chk.rho == pytest.approx(rho, rel=1e-10)
    assert chk.quadratic == pytest.approx(q0, rel=1e-7)
    assert chk.open_loop == pytest.approx(ref0.J_open / ref0.J_ref, rel=1e-9)
    assert chk.quadratic_bound is not None
    assert q0 * (1 - 1e-7) <= chk.quadratic_bound <= q0 * (1 + 1e-4)
    # the synchronised tap (the paper's timing) is the theta = 0 value
    ws = dataclasses.replace(w, timing="sample")
    M, W_tip, W_u = ref.loop(K)
    P_tip = _dlyap(M, W_tip)
    _, aux0 = gain_loss(ss, K, TAU, N, ws)
    assert float(aux0["J_tip"]) == pytest.approx(ref.x_d @ P_tip @ ref.x_d, rel=1e-7)


def test_full_order_certificate_exact_cost_against_the_reference(deployed):
    """The same gain closed around the full-order FE model (every mode, 48 states, the
    tap synchronised with a sample):
    certification's exact cost (covariance doubling) against the reference summed
    forward period by period (no Lyapunov solver, every term >= 0), and its open loop
    against SciPy's continuous Gramian. This is the number that read -1.2 for 0.353 when
    the cost was taken through an eigendecomposition (issue 17's history)."""
    cfg, ss, w, _, K = deployed
    full = full_order_state_space(cfg)
    # the tap synchronised with a sample (no sample inside it; an ideal impulse would
    # excite the FE modes above the Gauss rule's reach): the tap at any instant is the
    # next test's, on the design model
    w = dataclasses.replace(w, timing="sample")
    ref = Reference(full, TAU, N, float(w.r0), float(w.tap_duration))
    ref.Xbar, ref.pre = np.outer(ref.x_d, ref.x_d), 0.0
    J_ref = float(w.tip_reference)          # jbeam normalises by the design model's
    Jt, Ju, rho = ref.cost(K, iterate=True)
    V = float(w.voltage_limit)
    q = Jt / J_ref + float(w.effort_weight) * Ju / (V**2 * float(w.effort_time))
    chk = check_loop(full, TAU, N, K, w)
    assert chk.rho == pytest.approx(rho, rel=1e-9) and rho < 1
    assert chk.open_loop == pytest.approx(ref.J_open / J_ref, rel=1e-7)
    assert chk.quadratic == pytest.approx(q, rel=1e-6)
    # a random gain of this size does worse than no control on the beam as built: the
    # full-order check is not a formality
    assert chk.quadratic > chk.open_loop > 0


# --- (a2) the tap while the loop acts (SPEC §17) ------------------------------------------

def through_the_tap(ref: Reference, ss, K, weights, theta):
    """The loop followed through a half-sine tap that ends ``theta`` before a sample,
    by ``scipy.linalg.expm`` of the beam, the pulse (an undamped oscillator, as
    ``_half_sine_state``) and the held input together, one exponential per piece
    between events (sub-interval boundaries, samples, the tap's end), the tip energy of
    each piece by Van Loan's exponential (reduced models).

    Returns ``(x at the first sample after the tap, cost from the tap's start to it
    (tip / J_ref + weighted effort), held voltages before it (k, m))``."""
    A, B, C, c = ref.A, ref.B, ref.C, ref.c
    n, m = B.shape
    T, r0 = float(weights.tap_duration), float(weights.r0)
    nu = np.pi / T
    k = n + 2 + m
    F = np.zeros((k, k))
    F[:n, :n], F[:n, n], F[:n, n + 2:] = A, np.asarray(ss.E, float)[:, 0], B
    F[n, n + 1], F[n + 1, n] = 1.0, -nu**2
    ct = np.concatenate([c, np.zeros(2 + m)])
    big = np.block([[-F.T, np.outer(ct, ct)], [np.zeros((k, k)), F]])
    tau, D = ref.tau, ref.tau / ref.N
    J = float(weights.tip_reference)
    ew = float(weights.effort_weight) / (float(weights.voltage_limit) ** 2
                                          * float(weights.effort_time))
    start, end = -theta - T, -theta
    n_in = sum(1 for j in range(1, 64) if j * tau < theta + T)      # samples inside
    events = [(end, "end", None), (0.0, "final", None)]
    events += [(-j * tau + l * D, "hold", (l, l == 0)) for j in range(n_in, 0, -1)
               for l in range(ref.N)]
    wv = np.zeros(k)
    wv[n + 1] = nu**2 * r0 / 2                # f(0) = 0, f'(0): f = (pi r0 / 2T) sin
    t, cost, held, y = start, 0.0, [], None
    Kl = np.asarray(K, float).reshape(ref.N, m, -1)
    for b, kind, arg in sorted(events, key=lambda e: e[0]):
        if b > t:
            E_ = sl.expm(big * (b - t))
            cost += float(wv @ (E_[k:, k:].T @ E_[:k, k:]) @ wv) / J
            cost += ew * (b - t) * float(wv[n + 2:] @ wv[n + 2:])
            wv = E_[k:, k:] @ wv
            t = b
        if kind == "end":
            wv[n:n + 2] = 0.0                  # the pulse stops
        elif kind == "hold":
            l, sample = arg
            if sample:
                y = C @ wv[:n]
            wv[n + 2:] = Kl[l] @ y
            held.append(wv[n + 2:].copy())
    return wv[:n], cost, np.array(held).reshape(-1, m)


def _theta_rule(T, tau, panels=6):
    """Composite 8-node Gauss rule over theta in [0, tau), split where the number of
    samples inside the tap changes (the integrand has a kink there)."""
    cuts = sorted({0.0, tau} | {j * tau - T for j in range(1, 64) if 0 < j * tau - T < tau})
    xi, wq = np.polynomial.legendre.leggauss(8)
    th, wt = [], []
    for a, b in zip(cuts[:-1], cuts[1:]):
        for p in range(panels):
            lo, hi = a + (b - a) * p / panels, a + (b - a) * (p + 1) / panels
            th.append(lo + (hi - lo) * (xi + 1) / 2)
            wt.append((hi - lo) * wq / 2)
    return np.concatenate(th), np.concatenate(wt)


@pytest.mark.parametrize("duration", [5e-4, 1e-2])
def test_the_tap_while_the_loop_acts_against_the_reference(deployed, duration):
    """SPEC §17: certification's exact cost, its bound and worst-phase peak for a tap
    shorter (0.5 ms, 1 in 8 samples falls inside it) and longer (10 ms, 2 or 3 samples
    inside) than tau, against the tap followed through the loop by ``expm`` (above),
    averaged over theta by a composite Gauss rule, and the loop's cost from the first
    sample after the tap by SciPy's discrete Lyapunov solver; the voltages held while
    the tap pushes, on certification's own phase grid, against the same reference."""
    cfg, ss, w, ref, K = deployed
    w = dataclasses.replace(w, tap_duration=duration)
    J, V = float(w.tip_reference), float(w.voltage_limit)
    M, W_tip, W_u = ref.loop(K)
    P = _dlyap(M, W_tip / J + float(w.effort_weight) * W_u / (V**2 * float(w.effort_time)))
    th, wt = _theta_rule(duration, TAU)
    total = 0.0
    for t, wq in zip(th, wt):
        x, pre, _ = through_the_tap(ref, ss, K, w, t)
        total += wq / TAU * (pre + x @ P @ x)
    chk = check_loop(ss, TAU, N, K, w)
    assert chk.quadratic == pytest.approx(total, rel=1e-7)
    assert total * (1 - 1e-7) <= chk.quadratic_bound <= total * (1 + 1e-4)
    # the voltages before the first sample after the tap (the certificate's peak is
    # over these and the whole response after it)
    grid = TAU * np.arange(0, 256, 7) / 256
    pre_peak = max(float(np.abs(through_the_tap(ref, ss, K, w, t)[2]).max(initial=0.0))
                   for t in grid)
    assert pre_peak > 0 and max(chk.peak_voltage) >= pre_peak * (1 - 1e-9)
    # K = 0: the cost is the open loop's, counted from the tap's start
    chk0 = check_loop(ss, TAU, N, 0 * K, w)
    assert chk0.quadratic == pytest.approx(chk0.open_loop, rel=1e-9)


# --- (b) the brute force on a small mesh against an exhaustive SciPy loop ----------------

SMALL_N = 6


def _small_config(actuator, sensor):
    return config_from_dict({"beam": {"n_elements": 4},
                             "patches": {"layout_elements": 4, "actuators": [actuator],
                                         "sensors": [sensor]}})


def _layouts():
    return [(a, s) for a, s in itertools.permutations(range(1, 5), 2)]


def _reference_minimum(ref, weights, scale, starts):
    """min over K of the reference's quadratic cost: L-BFGS-B (SciPy, finite-difference
    gradients) in the scaled gain K = Kt * scale from each start; the best value."""
    shape = (ref.N * ref.B.shape[1], ref.C.shape[0])

    def f(kt):
        v = ref.quadratic(kt.reshape(shape) * scale[None, :], weights)
        return v if np.isfinite(v) else 1e3

    best = np.inf
    for z0 in starts(shape[0] * shape[1]):
        res = minimize(f, z0, method="L-BFGS-B",
                       options={"ftol": 1e-14, "gtol": 1e-9, "maxiter": 500})
        best = min(best, res.fun)
    return best


@pytest.mark.slow          # ~100 s CPU: 30 s the batched solver's compile, the rest SciPy
@pytest.mark.timeout(1800)
def test_brute_force_on_a_small_mesh_against_an_exhaustive_scipy_loop():
    """Every layout of one actuator and one sensor on a 4-element beam (12 layouts) at
    tau = 4 ms, N = 6, with the voltage limit off (voltage_weight = 0: the quadratic cost
    alone, so both sides solve the same smooth problem): jbeam's batched gain solver
    (solve_gains, L-BFGS from K = 0, one compilation for all layouts) against SciPy's
    L-BFGS-B on the NumPy reference cost from K = 0 and a random start (a second random
    start found the same minima to 1e-11).

    Agreement asked: the same best layout (the runner-up is 1.3 % behind), and every
    layout's cost within 1e-6 of the reference's minimum, relative, either way. Measured:
    within 4e-8 (jbeam's L-BFGS stops after 3 x 60 iterations, L-BFGS-B's finite
    differences near 1e-8; both descend the same function: jbeam's Gauss rule on the
    tip and the reference's exact Gramian agree to 1e-11, and jbeam's stability
    barrier, which its solver descends too, is below 1e-10 at rho <= 0.91)."""
    base = _small_config(1, 3)
    w = dataclasses.replace(calibrated_weights(base), voltage_weight=0.0)
    layouts = _layouts()
    cfgs = [_small_config(a, s) for a, s in layouts]
    sss = [build_state_space(c) for c in cfgs]
    m, p = 1, 1
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *sss)
    centres = np.array([np.concatenate([c.patches.actuator_centres, c.patches.sensor_centres])
                        for c in cfgs])
    B = len(layouts)
    K, loss, aux = solve_gains(batch, np.full(B, TAU), np.full(B, SMALL_N), w,
                               np.zeros((B, SMALL_N * m, p)), centres,
                               float(base.patches.length), n_max=SMALL_N)
    ours = np.asarray(aux["quadratic"])
    rng = np.random.default_rng(0)
    ref_min = []
    for ss in sss:
        ref = Reference(ss, TAU, SMALL_N, float(w.r0), float(w.tap_duration), panels=8)
        ref.J_ref = float(w.tip_reference)            # one J_ref for every layout
        y = np.abs(ref.x_theta @ ref.C.T).max(axis=0)
        scale = float(w.voltage_limit) / y
        ref_min.append(_reference_minimum(
            ref, w, scale,
            lambda n: [np.zeros(n), 0.3 * rng.standard_normal(n)]))
    ref_min = np.array(ref_min)
    assert np.all(np.isfinite(ref_min)) and np.all(ref_min < 1.0)
    assert int(np.argmin(ours)) == int(np.argmin(ref_min)), (layouts[int(np.argmin(ours))],
                                                             layouts[int(np.argmin(ref_min))])
    np.testing.assert_allclose(ours, ref_min, rtol=1e-6, atol=0)
    # the ranking is not a tie: the best layout is clearly better than the median
    assert ref_min.min() < 0.95 * np.median(ref_min)


def test_a_synchronised_tap_longer_than_tau_is_refused_with_the_reason():
    """The synchronised model (the tap ending on a sample, the loop acting from it) has no
    sample inside a tap up to tau long; a longer one is refused at parsing, naming the
    keys and the way out (SPEC §17: timing = "any" follows the tap through the loop);
    the same tap at any instant, and a synchronised one of tau, load."""
    from jbeam.errors import ConfigError

    with pytest.raises(ConfigError, match=r"duration = 0.01 s with timing = \"sample\" "
                       r"and \[control\].tau = 0.004 s: .* use timing = \"any\""):
        config_from_dict({"disturbance": {"timing": "sample", "duration": 0.01}})
    config_from_dict({"disturbance": {"timing": "any", "duration": 0.01}})
    config_from_dict({"disturbance": {"timing": "sample", "duration": 0.004}})


def test_the_full_order_loop_through_the_tap_against_a_stiff_integrator(deployed):
    """The beam as built (48 states, overdamped fast modes) through a 0.5 ms tap with a
    sample 0.14 ms before its end: the sensors' reading at that sample, the voltages held
    after it and the state at the next sample (``tap_loop.straddle_response``) against
    ``scipy.integrate.solve_ivp`` (Radau, rtol 1e-11) of ``x' = A x + B u + E f(t)``. On
    the charge amplifier that reading carries the FE modes' near-static response to the
    force, which the 3-mode model does not: the test also holds that it differs."""
    from scipy.integrate import solve_ivp

    from jbeam.control import tap_loop
    from jbeam.control.arrival import open_loop_gramian

    cfg, ss, w, _, K = deployed
    T, theta = float(w.tap_duration), 0.003859375
    reading = {}
    for name, model in (("reduced", ss), ("full", full_order_state_space(cfg))):
        A, B, E, C = (np.asarray(a, float) for a in (model.A, model.B, model.E, model.C))
        q = model.C_tip[0] / jnp.sqrt(w.tip_reference)
        pc = tap_loop.tap_pieces(model, q, open_loop_gramian(model.omega, model.zeta, q),
                                 float(w.r0), T)
        x0, _, peak, samples = tap_loop.straddle_response(pc, TAU, N, K, np.asarray([theta]),
                                                          effort_scale=0.0)
        a, ts = np.pi * float(w.r0) / (2 * T), -theta - T

        def run(x, t0, t1, u, on):
            f = lambda t, z: A @ z + B @ u + E[:, 0] * (a * np.sin(np.pi * (t - ts) / T)
                                                        if on else 0.0)
            return solve_ivp(f, (t0, t1), x, method="Radau", rtol=1e-11,
                             atol=1e-24).y[:, -1]

        x = run(np.zeros(A.shape[0]), ts, -TAU, np.zeros(B.shape[1]), True)
        y = C @ x
        np.testing.assert_allclose(C @ samples[0, 0], y, rtol=1e-8)
        top = 0.0
        for l, Kl in enumerate(np.asarray(K).reshape(N, B.shape[1], -1)):
            u = Kl @ y
            top = max(top, float(np.abs(u).max()))
            t0, t1 = -TAU + l * TAU / N, -TAU + (l + 1) * TAU / N
            if t0 < -theta:
                x = run(x, t0, min(t1, -theta), u, True)
            if t1 > -theta:
                x = run(x, max(t0, -theta), t1, u, False)
        assert float(peak.max()) == pytest.approx(top, rel=1e-8)
        np.testing.assert_allclose(x0[0], x, rtol=1e-7, atol=1e-8 * np.abs(x).max())
        reading[name] = y
    assert np.abs(reading["full"] - reading["reduced"]).max() > 0.2 * np.abs(reading["full"]).max()
