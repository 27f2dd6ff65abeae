"""Zero-order-hold sampling, the tau and delta systems, Gamma_N, and sampled-pair checks.

Symbols (SPEC §7): ``tau`` is the output-sampling interval [s]; ``N`` the number of
sub-intervals; ``Delta = tau / N``. The *tau system* ``(Phi_tau, Gamma_tau)`` samples the
plant at tau, the *delta system* ``(Phi, Gamma)`` at Delta, and
``Gamma_N = [Phi^{N-1} Gamma, ..., Phi Gamma, Gamma]`` (n x N m) maps the N held inputs
of one tau period to the state at its end.

The JAX functions (:func:`zoh`, :func:`sampled_systems`, :func:`lifted_input_matrix`) are
differentiable; the rank tests (:func:`controllability_index`, :func:`check_observable`)
are host-side NumPy and work on an equilibrated system, because the raw matrices mix
magnitudes of 1e-10 and 1e+3.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import scipy.linalg as sl

from jbeam.compilation_cache import quick_jit
from jbeam.errors import SamplingError, check_finite
from jbeam.pytree import pytree_dataclass

__all__ = ["SampledSystems", "zoh", "sampled_systems", "lifted_input_matrix",
           "controllability_index", "check_observable", "unobservable_modes",
           "equilibrate", "oscillator_response", "modal_transition", "modal_sampled_systems"]


@pytree_dataclass
class SampledSystems:
    """The plant sampled at tau and at Delta = tau / N.

    Attributes:
        Phi_tau: (n, n) state transition over tau.
        Gamma_tau: (n, m) ZOH input matrix over tau.
        Phi: (n, n) transition over Delta.
        Gamma: (n, m) ZOH input matrix over Delta.
        Gamma_N: (n, N m) lifted input matrix.
        tau: the sampling interval [s].
    """

    Phi_tau: Any
    Gamma_tau: Any
    Phi: Any
    Gamma: Any
    Gamma_N: Any
    tau: Any

    @property
    def N(self) -> int:
        return self.Gamma_N.shape[-1] // self.Gamma.shape[-1]


def _balancing_scale(A, iterations: int = 8):
    """Diagonal d (powers of 2) with ``diag(d) A diag(d)^-1`` balanced (Osborne's
    iteration, simultaneous half steps). A stop-gradient: the similarity is exact for any d."""
    A = jax.lax.stop_gradient(jnp.abs(A))
    off = A * (1 - jnp.eye(A.shape[0], dtype=A.dtype))
    d = jnp.ones(A.shape[0], A.dtype)
    for _ in range(iterations):
        scaled = d[:, None] * off / d[None, :]
        rows, cols = scaled.sum(1), scaled.sum(0)
        ok = (rows > 0) & (cols > 0)
        # half steps: simultaneous full steps overshoot (row i and column i both move)
        ratio = jnp.where(ok, (rows / jnp.where(ok, cols, 1.0)) ** 0.25, 1.0)
        d = d / jnp.exp2(jnp.round(jnp.log2(ratio)))
    return d


def zoh(A, B, h):
    """Zero-order-hold sampling over ``h`` [s] from one ``expm([[A, B], [0, 0]] h)``.

    The augmented matrix is balanced by a diagonal similarity first (states scaled so
    that ``A`` is balanced, inputs so that ``B`` matches), because the raw modal ``A``
    mixes 1 and omega^2 ~ 1e8 and JAX's ``expm`` returns NaN past its squaring limit.

    Args:
        A: (n, n); B: (n, m); h: interval [s].

    Returns:
        Phi (n, n) = e^{A h}, Gamma (n, m) = int_0^h e^{A s} ds B.
    """
    n, m = A.shape[0], B.shape[1]
    d = _balancing_scale(A)
    A_b = d[:, None] * A / d[None, :]
    B_b = d[:, None] * B
    b = jax.lax.stop_gradient(jnp.linalg.norm(A_b) / jnp.maximum(jnp.linalg.norm(B_b), 1e-300))
    aug = jnp.zeros((n + m, n + m), A.dtype).at[:n, :n].set(A_b).at[:n, n:].set(B_b * b)
    F = jsl.expm(aug * h)
    Phi = F[:n, :n] / d[:, None] * d[None, :]
    Gamma = F[:n, n:] / (b * d[:, None])
    return Phi, Gamma


def lifted_input_matrix(Phi, Gamma, N: int):
    """``Gamma_N = [Phi^{N-1} Gamma, ..., Phi Gamma, Gamma]`` (n, N m)."""
    blocks = [Gamma]
    for _ in range(N - 1):
        blocks.append(Phi @ blocks[-1])
    return jnp.concatenate(blocks[::-1], axis=1)


def sampled_systems(A, B, tau, N: int) -> SampledSystems:
    """The tau and delta systems and Gamma_N of ``(A, B)`` (differentiable in A, B, tau)."""
    Phi_tau, Gamma_tau = zoh(A, B, tau)
    Phi, Gamma = zoh(A, B, tau / N)
    return SampledSystems(Phi_tau=Phi_tau, Gamma_tau=Gamma_tau, Phi=Phi, Gamma=Gamma,
                          Gamma_N=lifted_input_matrix(Phi, Gamma, N), tau=tau)


def equilibrate(Phi, B=None, C=None):
    """Diagonal state similarity that balances ``Phi`` (scipy ``matrix_balance``).

    Returns ``(s, Phi_s, B_s, C_s)`` with ``Phi_s = S Phi S^-1``, ``B_s = S B``,
    ``C_s = C S^-1``, ``S = diag(s)``; ranks and eigenvalues are unchanged.
    """
    Phi = np.asarray(Phi, dtype=float)
    # with permute=False LAPACK's gebal leaves the permutation output unset, and SciPy
    # casts it to int: "RuntimeWarning: invalid value encountered in cast" on the user's
    # screen (seen in `jbeam optimize` on a 12-element beam) for a value not used here
    with np.errstate(invalid="ignore"):
        _, (scale, _) = sl.matrix_balance(Phi, permute=False, separate=True)
    s = 1.0 / scale                      # matrix_balance returns T with T^-1 Phi T
    Phi_s = (s[:, None] * Phi) / s[None, :]
    B_s = None if B is None else s[:, None] * np.asarray(B, dtype=float)
    C_s = None if C is None else np.asarray(C, dtype=float) / s[None, :]
    return s, Phi_s, B_s, C_s


def _rank(M, rtol):
    sv = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(sv > rtol * sv[0])) if sv.size and sv[0] > 0 else 0


def controllability_index(Phi, Gamma, *, rtol: float = 1e-10) -> int:
    """Smallest nu with ``rank [Gamma, Phi Gamma, ..., Phi^{nu-1} Gamma] = n``.

    Rank is taken on the equilibrated pair with rows and columns of the Krylov matrix
    normalised (state and input scalings leave the rank unchanged).

    Raises:
        SamplingError: if ``(Phi, Gamma)`` is not controllable.
    """
    check_finite("Phi", Phi)
    check_finite("Gamma", Gamma)
    _, Phi_s, G_s, _ = equilibrate(Phi, B=Gamma)
    n = Phi_s.shape[0]
    blocks = [G_s]
    for nu in range(1, n + 1):
        W = np.concatenate(blocks, axis=1)
        W = W / np.maximum(np.linalg.norm(W, axis=1, keepdims=True), 1e-300)
        W = W / np.maximum(np.linalg.norm(W, axis=0, keepdims=True), 1e-300)
        if _rank(W, rtol) == n:
            return nu
        blocks.append(Phi_s @ blocks[-1])
    raise SamplingError(f"the delta system (Phi, Gamma) is not controllable (rank < n = "
                        f"{n}): {_uncontrollable_cause(Phi, Gamma)}")


def _uncontrollable_cause(Phi, Gamma) -> str:
    """Why a sampled pair failed the rank test, read off Phi's eigenvalues z = e^{lambda
    Delta} (|log z| = omega Delta, arg z = omega_d Delta) and Gamma's rows."""
    Phi, Gamma = np.asarray(Phi, dtype=float), np.asarray(Gamma, dtype=float)
    z = np.linalg.eigvals(Phi)
    w = np.abs(np.log(np.where(z == 0, 1e-300, z).astype(complex)))   # omega Delta
    r = Phi.shape[0] // 2
    rows = np.linalg.norm(Gamma, axis=1)
    if rows.max(initial=0.0) == 0.0:
        return "no actuator reaches any mode (Gamma = 0): check [piezo].d15 and [patches]"
    if w.max() < 1e-2:
        return (f"Delta = tau / N is far shorter than the modes' periods (omega Delta = "
                f"{w.min():.2g} .. {w.max():.2g}): over one Delta the beam barely moves, so "
                "the sampled pair is numerically the identity and no gain within float64 "
                "can steer it - raise [control].tau (or lower [control].N) to a fraction of "
                "the slowest mode's period (jbeam modes lists them)")
    if r and rows.size == 2 * r:
        weak = [i for i in range(r) if max(rows[i], rows[r + i]) <= 1e-9 * rows.max()]
        if weak:
            return (f"mode {weak[0] + 1} is not reached by any actuator (its row of Gamma "
                    "is zero): move the actuators off its nodes ([patches])")
    theta = np.abs(np.angle(z))
    near = (np.abs(np.sin(theta)) < 0.05) & (np.abs(z.imag) > 0) | \
        ((np.abs(theta - np.pi) < 0.05) & (w > 1e-2))
    if near.any():
        return ("omega_d Delta is near a multiple of pi for a mode (its two sampled poles "
                "nearly coincide): change [control].tau or [control].N")
    return ("a mode is not reached by the actuators, or two modes' sampled poles coincide; "
            "change [patches] or [control].tau")


def unobservable_modes(Phi_tau, C, *, rtol: float = 1e-8) -> list[int]:
    """0-based modes whose sampled pole fails the PBH observability test.

    For mode i (states i and r+i of the modal state) the eigenvalue z_i of Phi_tau is
    tested with ``rank [z_i I - Phi_tau; C] < n`` on the equilibrated pair.
    """
    _, Phi_s, _, C_s = equilibrate(Phi_tau, C=C)
    n = Phi_s.shape[0]
    r = n // 2
    z_all = np.linalg.eigvals(Phi_s)
    lost = []
    for i in range(r):
        # the eigenvalue of the mode-i block
        block = Phi_s[np.ix_([i, r + i], [i, r + i])]
        z_block = np.linalg.eigvals(block)
        for z in z_block:
            z = z_all[np.argmin(np.abs(z_all - z))]
            Cn = C_s / max(np.abs(C_s).max(), 1e-300)
            M = np.concatenate([z * np.eye(n) - Phi_s, Cn], axis=0)
            sv = np.linalg.svd(M, compute_uv=False)
            if sv[-1] <= rtol * max(sv[0], 1.0):
                lost.append(i)
                break
    return lost


def check_observable(Phi_tau, C, omega, tau, *, rtol: float = 1e-8) -> None:
    """Raise :class:`SamplingError` naming the mode if ``(Phi_tau, C)`` is unobservable.

    Args:
        Phi_tau: (n, n) modal-state transition over tau.
        C: (p, n) output matrix.
        omega: (r,) natural frequencies [rad/s] (for the diagnosis).
        tau: sampling interval [s].
    """
    check_finite("Phi_tau", Phi_tau)
    lost = unobservable_modes(Phi_tau, C, rtol=rtol)
    if lost:
        omega = np.asarray(omega)
        Phi = np.asarray(Phi_tau, dtype=float)
        r = Phi.shape[0] // 2
        parts, causes = [], []
        for i in lost:
            # the mode's sampled poles z = e^{(-sigma +- i omega_d) tau} give its decay
            z = np.linalg.eigvals(Phi[np.ix_([i, r + i], [i, r + i])])
            slowest = float(np.max(np.abs(z)))
            sigma = -float(np.log(max(float(np.sqrt(np.prod(np.abs(z)))), 1e-300))) / tau
            zeta = sigma / omega[i]
            wd = omega[i] * float(np.sqrt(max(1.0 - zeta**2, 0.0)))
            k = wd * tau / np.pi
            parts.append(f"mode {i + 1} (damped frequency f_d = {wd / (2 * np.pi):.4g} Hz, "
                         f"zeta = {zeta:.3g}, omega*tau/pi = {k:.4f} at f_d)")
            if slowest < 1e-3:
                causes.append(
                    f"mode {i + 1} decays by a factor {slowest:.2g} within tau (zeta*omega*"
                    f"tau = {sigma * tau:.3g}): a fast stable mode, not an aliasing "
                    "problem - leave it out of [control].designed_modes or lower "
                    "[damping].beta")
            elif zeta < 1 and round(k) >= 1 and abs(k - round(k)) < 0.02:
                causes.append(
                    f"mode {i + 1} has omega_d*tau = {round(k)} pi: its two sampled poles "
                    "coincide and samples at tau cannot tell its states apart - change "
                    "[control].tau")
            else:
                causes.append(f"the sensors do not see mode {i + 1} - move them "
                              "([patches].sensor_centres)")
        raise SamplingError(
            f"(Phi_tau, C) is not observable at tau={tau:g} s: lost {', '.join(parts)}; "
            + "; ".join(causes) + ".")


# --- closed-form sampling of the modal model (SPEC §15) ------------------------------

def oscillator_response(omega, zeta, t):
    """``e^{-sigma t} c(t)`` and ``e^{-sigma t} s(t)`` of ``q'' + 2 zeta omega q' + omega^2 q``.

    With ``sigma = zeta omega`` and ``lambda = omega^2 (1 - zeta^2)`` (either sign),
    ``c = cos(sqrt(lambda) t)``, ``s = sin(sqrt(lambda) t) / sqrt(lambda)`` (cosh and
    sinh for lambda < 0, a series near lambda t^2 = 0), so under-, critically and
    overdamped modes are one smooth formula. Overdamped terms are written as
    ``(e^{-(sigma - k) t} +- e^{-(sigma + k) t}) / 2`` so nothing overflows.

    Args:
        omega: natural frequencies [rad/s]; zeta: damping ratios (>= 0); t: times [s]
            (all broadcast together).

    Returns:
        (Ec, Es): the two functions, Es in [s].
    """
    sigma = zeta * omega
    lam = omega**2 * (1.0 - zeta**2)
    x = lam * t**2
    pos, neg = x > 1e-2, x < -1e-2
    small = ~(pos | neg)
    decay = jnp.exp(-sigma * t)
    k_p = jnp.sqrt(jnp.where(pos, lam, 1.0))
    k_n = jnp.sqrt(jnp.where(neg, -lam, 1.0))
    slow = jnp.exp(-jnp.where(neg, sigma - k_n, 0.0) * t)
    fast = jnp.exp(-jnp.where(neg, sigma + k_n, 0.0) * t)
    xs = jnp.where(small, x, 0.0)
    c_series = 1 - xs / 2 + xs**2 / 24 - xs**3 / 720 + xs**4 / 40320
    s_series = t * (1 - xs / 6 + xs**2 / 120 - xs**3 / 5040 + xs**4 / 362880)
    Ec = jnp.where(pos, decay * jnp.cos(k_p * t),
                   jnp.where(neg, 0.5 * (slow + fast), decay * c_series))
    Es = jnp.where(pos, decay * jnp.sin(k_p * t) / k_p,
                   jnp.where(neg, 0.5 * (slow - fast) / k_n, decay * s_series))
    return Ec, Es


def modal_transition(omega, zeta, t):
    """Per-mode ZOH blocks at time(s) t: ``(phi, gam)``.

    ``phi[..., i] = [[qq, qv], [vq, vv]]`` is ``e^{A_i t}`` of mode i's oscillator
    ``(q, qdot)`` and ``gam[..., i] = [gq, gv] = int_0^t e^{A_i s} ds [0; 1]``.
    Shapes: t broadcast against (r,); phi (..., r, 2, 2), gam (..., r, 2).
    """
    t = jnp.asarray(t)[..., None]
    Ec, Es = oscillator_response(omega, zeta, t)
    sigma = zeta * omega
    qq = Ec + sigma * Es
    phi = jnp.stack([jnp.stack([qq, Es], -1),
                     jnp.stack([-omega**2 * Es, Ec - sigma * Es], -1)], -2)
    gam = jnp.stack([(1.0 - qq) / omega**2, Es], -1)
    return phi, gam


def _modal_blocks_to_state(phi):
    """(r, 2, 2) per-mode blocks -> (2r, 2r) matrix in jbeam's state order (g, gdot)."""
    return jnp.block([[jnp.diag(phi[:, 0, 0]), jnp.diag(phi[:, 0, 1])],
                      [jnp.diag(phi[:, 1, 0]), jnp.diag(phi[:, 1, 1])]])


def _modal_input(gam, B_modal):
    """(r, 2) per-mode input responses and (r, m) modal input rows -> (2r, m)."""
    return jnp.concatenate([gam[:, 0:1] * B_modal, gam[:, 1:2] * B_modal], axis=0)


def modal_sampled_systems(omega, zeta, B_modal, tau, N, *, n_max: int | None = None
                          ) -> SampledSystems:
    """The tau and delta systems and Gamma_N of the modal model, in closed form (SPEC §15).

    For ``A = [[0, I], [-diag(omega^2), -diag(2 zeta omega)]]`` and ``B = [0; B_modal]``
    every matrix is a per-mode closed form (:func:`modal_transition`); it equals
    :func:`sampled_systems` (balanced ``expm``) to round-off and is smooth in tau, omega
    and zeta, including critically and overdamped modes.

    Args:
        omega: (r,) [rad/s]; zeta: (r,) damping ratios; B_modal: (r, m) modal inputs
            (the lower half of B); tau: [s].
        N: sub-intervals. A Python int, or - with ``n_max`` - a traced integer
            ``1 <= N <= n_max``: then ``Gamma_N`` is (2r, n_max m) with the blocks of the
            sub-intervals ``l >= N`` zero, so one compiled function serves every N.

    Returns:
        :class:`SampledSystems` (``Gamma_N`` padded when ``n_max`` is given).

    One compiled call from the host (op by op its ~60 small kernels compiled one by
    one, ~1.4 s in each process); inlined into a caller's trace.
    """
    if n_max is None:
        return _sampled_static_N(omega, zeta, B_modal, tau, int(N))
    return _sampled_traced_N(omega, zeta, B_modal, tau, N, n_max=int(n_max))


def _modal_sampled_systems(omega, zeta, B_modal, tau, N, *, n_max: int | None = None
                           ) -> SampledSystems:
    """The body of :func:`modal_sampled_systems` (traceable)."""
    width = N if n_max is None else n_max
    dtype = jnp.result_type(omega)
    Delta = tau / jnp.asarray(N).astype(dtype)
    phi_tau, gam_tau = modal_transition(omega, zeta, tau)
    phi_d, gam_d = modal_transition(omega, zeta, Delta)
    l = jnp.arange(width)
    k = jnp.maximum(N - 1 - l, 0).astype(dtype)               # block l = Phi^(N-1-l) Gamma
    phi_k, _ = modal_transition(omega, zeta, k * Delta)       # (width, r, 2, 2)
    blocks = jnp.einsum("lrij,rj->lri", phi_k, gam_d)         # (width, r, 2)
    blocks = jnp.where((l < N)[:, None, None], blocks, 0.0)
    # block l of the columns is _modal_input(blocks[l], B_modal), formed in one product
    # (a concatenation of the width blocks was a slow copy fusion under vmap)
    r, m = B_modal.shape
    Gamma_N = (blocks.transpose(2, 1, 0)[:, :, :, None] * B_modal[None, :, None, :]
               ).reshape(2 * r, width * m)
    return SampledSystems(Phi_tau=_modal_blocks_to_state(phi_tau),
                          Gamma_tau=_modal_input(gam_tau, B_modal),
                          Phi=_modal_blocks_to_state(phi_d),
                          Gamma=_modal_input(gam_d, B_modal), Gamma_N=Gamma_N, tau=tau)


_sampled_static_N = quick_jit(_modal_sampled_systems, static_argnames=("N",))
_sampled_traced_N = quick_jit(_modal_sampled_systems, static_argnames=("n_max",))
