"""The beam as built: a fixed, seeded family of models and the cost of one gain on all.

SPEC §16 (issue 15, item 4). A built beam differs from its nominal model: the face
modulus, the densities, the thicknesses, d15 and the damping are known to a few per
cent. ``[robust]`` (:class:`jbeam.config.Robust`) gives a relative spread ``s_j`` for each
of these (0 = that one is exact); a *member* of the family is the nominal beam with
parameter ``j`` multiplied by ``1 + s_j z_j``, ``z`` in ``[-1, 1]^k`` (k the spreads > 0).

The members (:func:`family_offsets`), fixed by ``members`` and ``seed``:

* member 0 is the nominal beam (``z = 0``);
* members 1..M-1 are a Latin hypercube whose M-1 levels span ``[-1, 1]`` *end to end*
  (``linspace(-1, 1, M - 1)``): every perturbed parameter takes each level exactly once,
  so each spread's extremes ``+-s_j`` are members (a +-10 % face modulus is in every
  family with ``face_modulus = 0.1``), and its marginal is stratified evenly. The pairing
  of the levels across parameters is a seeded random permutation per parameter, the most
  space-filling (maximin distance) of 64 seeded candidates. A plain Sobol or random
  design would leave the extremes - where the worst member usually is - unsampled.

The family is one stacked pytree: :func:`family_state_space` maps the member offsets
through the *same* model functions as the nominal (:func:`jbeam.model.statespace.build_state_space`,
``jax.vmap`` over the members), so the layout, tau, N and the mesh are those of the
nominal design, and everything stays differentiable in the design variables.
:func:`family_loss` evaluates :func:`jbeam.design.objective.closed_loop_loss` of one gain K
on every member as one ``vmap`` axis and aggregates:

    loss = agg_i (tip_i + effort_i)  +  sum_i voltage_i  +  max_i barrier_i  +  overlap

with ``agg`` the mean (``aggregate = "mean"``) or the maximum (``"worst"``) over the
members; every member's voltage penalty enters at full weight (the limit holds for each
member, not on average), and the loss is ``1e3 + barrier`` if any member is unstable.
The normalisation ``J_ref`` is the nominal's (one fixed number: a softer member's
open-loop cost reads above 1). :func:`family_design_loss` is the whole pipeline from the
design variables, like :func:`jbeam.design.objective.design_loss`.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

from jbeam.config import ROBUST_SPREADS, Config, Robust
from jbeam.control.arrival import PHASES_CERTIFY
from jbeam.control.discretise import modal_sampled_systems
from jbeam.design.gains import LBFGS_ITERATIONS, PENALTY_STAGES, gain_scale, staged_gain
from jbeam.design.loop import LoopCheck, check_loop, loop_reasons
from jbeam.design.objective import (
    DesignParams,
    DesignSpace,
    LossWeights,
    calibrated_weights,
    candidate_config,
    closed_loop_loss,
    default_space,
    pad_gain,
    surrogate_gain,
)
from jbeam.errors import ConfigError
from jbeam.model.statespace import (
    StateSpace,
    build_model,
    build_state_space,
    full_order_state_space,
)

__all__ = ["Family", "family_offsets", "model_family", "member_config",
           "family_state_space", "family_loss", "family_gain_loss",
           "family_design_loss", "family_gain_scale", "solve_family_gain",
           "solve_family_gain_traced",
           "MemberCheck", "FamilyCertificate", "certify_family", "member_models",
           "AGGREGATES", "MAXIMIN_CANDIDATES"]

#: how the members' costs are combined
AGGREGATES = ("mean", "worst")
#: seeded candidate pairings of the Latin hypercube; the maximin one is kept
MAXIMIN_CANDIDATES = 64


@dataclasses.dataclass(frozen=True)
class Family:
    """A fixed family of models around a nominal beam (host, hashable settings).

    Attributes:
        keys: the perturbed parameters (``[robust]`` spread keys with a spread > 0), in
            :data:`jbeam.config.ROBUST_SPREADS` order.
        spreads: (k,) their relative spreads.
        offsets: (M, k) ``z`` of every member in ``[-1, 1]``, row 0 the nominal (zeros).
        aggregate: ``"mean"`` or ``"worst"``.
    """

    keys: tuple[str, ...]
    spreads: tuple[float, ...]
    offsets: tuple[tuple[float, ...], ...]
    aggregate: str = "mean"

    def __post_init__(self):
        if self.aggregate not in AGGREGATES:
            raise ConfigError(f"[robust].aggregate={self.aggregate!r}: must be one of "
                              f"{' | '.join(map(repr, AGGREGATES))}")
        unknown = [k for k in self.keys if k not in ROBUST_SPREADS]
        if unknown:
            raise ConfigError(f"family keys {unknown}: must be [robust] spread keys "
                              f"({', '.join(ROBUST_SPREADS)})")
        z = np.asarray(self.offsets, dtype=float).reshape(len(self.offsets), -1)
        if len(self.spreads) != len(self.keys) or (self.keys and z.shape[1] != len(self.keys)):
            raise ConfigError(f"family: {len(self.keys)} keys, {len(self.spreads)} spreads "
                              f"and offsets of shape {z.shape}: need one of each per key")
        if not np.all(np.abs(z) <= 1.0):
            raise ConfigError("family offsets: every z must lie in [-1, 1]")

    @property
    def size(self) -> int:
        """M, the number of members (the nominal included)."""
        return len(self.offsets)

    def factors(self) -> np.ndarray:
        """(M, len(ROBUST_SPREADS)) multipliers ``1 + s z`` of every spread key (ones for
        the keys that are not perturbed)."""
        out = np.ones((self.size, len(ROBUST_SPREADS)))
        z = np.asarray(self.offsets, dtype=float).reshape(self.size, -1)
        for j, key in enumerate(self.keys):
            out[:, ROBUST_SPREADS.index(key)] = 1.0 + self.spreads[j] * z[:, j]
        return out

    def describe(self, i: int) -> str:
        """``"member 3 (face_modulus +10 %, beta -4.3 %)"`` - the member and its
        perturbation; ``"member 0 (nominal)"``."""
        z = self.offsets[i]
        parts = [f"{k} {100 * s * zj:+.3g} %" for k, s, zj in zip(self.keys, self.spreads, z)
                 if zj != 0.0]
        return f"member {i} ({', '.join(parts) if parts else 'nominal'})"


def family_offsets(members: int, k: int, seed: int = 0, *,
                   candidates: int = MAXIMIN_CANDIDATES) -> np.ndarray:
    """(members, k) offsets ``z`` in ``[-1, 1]``: the nominal, then a maximin Latin
    hypercube whose ``members - 1`` levels span ``[-1, 1]`` end to end (module docstring).

    Deterministic for a given ``(members, k, seed)``.

    Raises:
        ConfigError: ``members < 3`` (the nominal plus both ends of every spread) or
        ``k < 0``.
    """
    if isinstance(members, bool) or not isinstance(members, (int, np.integer)) \
            or members < 3:
        raise ConfigError(f"[robust].members={members!r}: must be an integer >= 3 (the "
                          "nominal and both ends of every spread)")
    if k < 0:
        raise ConfigError(f"family dimension k={k}: must be >= 0")
    n = members - 1
    levels = np.linspace(-1.0, 1.0, n)
    if k == 0:
        return np.zeros((members, 0))
    rng = np.random.default_rng(seed)
    best, best_d = None, -np.inf
    for _ in range(candidates):
        Z = np.stack([levels[rng.permutation(n)] for _ in range(k)], axis=1)
        d = np.sqrt(((Z[:, None, :] - Z[None, :, :]) ** 2).sum(-1))
        d = d[np.triu_indices(n, 1)].min()
        if d > best_d:
            best, best_d = Z, d
    return np.concatenate([np.zeros((1, k)), best])


def model_family(robust: Robust | None = None, **override) -> Family | None:
    """The :class:`Family` of ``[robust]`` settings (None when every spread is 0: off).

    ``override`` replaces settings (``members=8``, ``face_modulus=0.1``, ...), validated
    as ``[robust]`` keys.
    """
    robust = dataclasses.replace(robust or Robust(), **override)
    if not robust.enabled:
        return None
    keys = robust.active
    z = family_offsets(robust.members, len(keys), robust.seed)
    return Family(keys=keys, spreads=tuple(robust.spreads[k] for k in keys),
                  offsets=tuple(tuple(float(v) for v in row) for row in z),
                  aggregate=robust.aggregate)


def member_config(config: Config, factors) -> Config:
    """``config`` with its physical parameters multiplied by ``factors`` (traceable).

    Args:
        config: the nominal design (its patches, tau, N are kept).
        factors: (len(ROBUST_SPREADS),) multipliers, in
            :data:`jbeam.config.ROBUST_SPREADS` order: face E and G (together), face
            density, piezo density, face thickness (both faces), piezo (core) thickness,
            d15, Rayleigh alpha, Rayleigh beta.
    """
    f = dict(zip(ROBUST_SPREADS, [factors[i] for i in range(len(ROBUST_SPREADS))]))
    beam = config.beam

    def face(layer):
        m = layer.material
        mat = dataclasses.replace(m, youngs_modulus=m.youngs_modulus * f["face_modulus"],
                                  shear_modulus=m.shear_modulus * f["face_modulus"],
                                  density=m.density * f["face_density"])
        return dataclasses.replace(layer, thickness=layer.thickness * f["face_thickness"],
                                   material=mat)

    pz = beam.piezo
    piezo = dataclasses.replace(pz, density=pz.density * f["piezo_density"],
                                d15=pz.d15 * f["d15"])
    beam = dataclasses.replace(beam, bottom_face=face(beam.bottom_face),
                               top_face=face(beam.top_face),
                               core_thickness=beam.core_thickness * f["piezo_thickness"],
                               piezo=piezo)
    return dataclasses.replace(config, beam=beam,
                               rayleigh_alpha=config.rayleigh_alpha * f["alpha"],
                               rayleigh_beta=config.rayleigh_beta * f["beta"])


def family_state_space(config: Config, family: Family) -> StateSpace:
    """The reduced (design) model of every member, one :class:`StateSpace` with a leading
    member axis (M, ...): :func:`jbeam.model.statespace.build_state_space` of
    :func:`member_config`, vmapped. Traceable and differentiable in ``config``'s leaves
    (patch centres, tau, ...)."""
    factors = jnp.asarray(family.factors())
    return jax.vmap(lambda f: build_state_space(member_config(config, f)))(factors)


def _aggregate(values, aggregate: str):
    if aggregate == "mean":
        return jnp.mean(values)
    if aggregate == "worst":
        return jnp.max(values)
    raise ConfigError(f"aggregate={aggregate!r}: must be one of "
                      f"{' | '.join(map(repr, AGGREGATES))}")


def family_loss(ss: StateSpace, K, tau, N, weights: LossWeights, centres=None,
                patch_length=None, *, aggregate: str = "mean", n_max: int | None = None):
    """The cost of one gain K on every member (module docstring); traceable.

    Args:
        ss: stacked :class:`StateSpace` (M, ...) (:func:`family_state_space`).
        K: (n_max m, p) POF gain [V/V], shared by every member (a built controller).
        tau: [s]; N: active sub-intervals (traced int, ``<= n_max``).
        weights: :class:`jbeam.design.objective.LossWeights` (the nominal's ``J_ref``).
        centres, patch_length: patch centres [m] and l_p [m] for the overlap term.
        aggregate: ``"mean"`` or ``"worst"`` over the members (static).
        n_max: width of the padded ``Gamma_N`` (default ``K.shape[0] // m``).

    Returns:
        (loss, aux): ``aux`` has the family's ``loss``, ``quadratic`` (aggregated),
        ``tip``, ``effort``, ``voltage``, ``barrier``, ``overlap``, ``peak_u`` (the worst
        member's), ``rho`` (the largest), and ``members``: a dict of (M,) arrays of every
        term of :func:`jbeam.design.objective.closed_loop_loss` per member.
    """
    m = ss.B.shape[-1]
    n_max = K.shape[0] // m if n_max is None else n_max
    r = ss.omega.shape[-1]
    N = jnp.asarray(N)

    def one(s):
        sy = modal_sampled_systems(s.omega, s.zeta, s.B[r:], tau, N, n_max=n_max)
        return closed_loop_loss(s, sy, K, weights, centres, patch_length, N)[1]

    per = jax.vmap(one)(ss)
    stable = jnp.all(per["rho"] < 1.0)
    quadratic = _aggregate(per["quadratic"], aggregate)
    voltage = jnp.sum(per["voltage"])
    barrier = jnp.max(per["barrier"])
    overlap = per["overlap"][0]
    total = quadratic + voltage + barrier + overlap
    total = jnp.where(stable, total, 1e3 + barrier + overlap)
    aux = {"loss": total, "quadratic": quadratic,
           "tip": _aggregate(per["tip"], aggregate),
           "effort": _aggregate(per["effort"], aggregate), "voltage": voltage,
           "barrier": barrier, "overlap": overlap, "peak_u": jnp.max(per["peak_u"]),
           "rho": jnp.max(per["rho"]), "members": per}
    return total, aux


@partial(jax.jit, static_argnames=("aggregate", "n_max"))
def _family_gain_loss(ss, K, tau, N, weights, centres, patch_length, *, aggregate, n_max):
    return family_loss(ss, K, tau, N, weights, centres, patch_length,
                       aggregate=aggregate, n_max=n_max)


def family_gain_loss(ss: StateSpace, K, tau, N: int, weights: LossWeights, centres=None,
                     patch_length=None, *, aggregate: str = "mean",
                     n_max: int | None = None):
    """:func:`family_loss` of gain K (N m, p) [V/V] on the stacked family ``ss`` at
    (tau, N), jitted once per ``(n_max, aggregate)`` (K padded) - the family's
    counterpart of :func:`jbeam.design.objective.gain_loss`. Returns (loss, aux)."""
    m = ss.B.shape[-1]
    n_max = N if n_max is None else max(n_max, N)
    c = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, dtype=jnp.float64)
    return _family_gain_loss(ss, pad_gain(K, N, n_max, m), jnp.asarray(tau, jnp.float64),
                             jnp.asarray(N), weights, c, lp, aggregate=aggregate,
                             n_max=n_max)


def family_design_loss(params: DesignParams, base: Config, weights: LossWeights,
                       family: Family, *, space: DesignSpace | None = None, N=None, K=None):
    """The whole differentiable pipeline on the family: params (and N) -> (loss, aux).

    The counterpart of :func:`jbeam.design.objective.design_loss`: the decoded layout and
    tau build every member (:func:`family_state_space`) and :func:`family_loss` scores one
    gain on all of them (aggregate ``family.aggregate``).

    Args:
        params, base, weights, space, N: as in :func:`jbeam.design.objective.design_loss`.
        family: the :class:`Family`.
        K: the deployed gain (n_max m, p) [V/V], gradient stopped (the envelope theorem,
            as in ``design_loss``). None: the least-norm surrogate ``Gamma_N K = G`` of
            the injection gain G designed on the *nominal* member (member 0) at the
            trained poles - one controller, scored on every member.
    """
    space = space or default_space(base)
    N = jnp.asarray(base.control.N if N is None else N)
    config, centres, frac, ratio = candidate_config(params, base, space)
    tau, patches = config.control.tau, config.patches
    ss = family_state_space(config, family)
    if K is not None:
        K = jax.lax.stop_gradient(jnp.asarray(K))
    else:
        s0 = jax.tree_util.tree_map(lambda a: a[0], ss)
        sy = modal_sampled_systems(s0.omega, s0.zeta, s0.B[s0.omega.shape[0]:], tau, N,
                                   n_max=space.n_max)
        K = surrogate_gain(s0, sy, space, frac, ratio, tau, weights)
    loss, aux = family_loss(ss, K, tau, N, weights, centres, patches.length,
                            aggregate=family.aggregate, n_max=space.n_max)
    return loss, {**aux, "tau": tau, "N": N}


def family_gain_scale(ss: StateSpace, tau, weights: LossWeights):
    """(p,) column scales of K for the family: the smallest over the members of
    :func:`jbeam.design.gains.gain_scale` (a unit of the scaled gain puts the limit on an
    actuator at the worst sample of the loudest member). Traceable."""
    return jnp.min(jax.vmap(lambda s: gain_scale(s, tau, weights))(ss), axis=0)


@partial(jax.jit, static_argnames=("aggregate", "n_max", "N"))
def _scaled_family_value_and_grad(kt, ss, c, tau, weights, centres, patch_length, *,
                                  aggregate, n_max, N):
    m, p = ss.B.shape[-1], c.shape[0]

    def f(z):
        K = jnp.zeros((n_max * m, p), z.dtype).at[:N * m].set(z.reshape(N * m, p) * c)
        return family_loss(ss, K, tau, N, weights, centres, patch_length,
                           aggregate=aggregate, n_max=n_max)[0]

    return jax.value_and_grad(f)(kt)


def solve_family_gain_traced(ss: StateSpace, tau, N, weights: LossWeights, K0, centres,
                             patch_length, n_max: int, stages, *, aggregate: str = "mean",
                             iterations: int = LBFGS_ITERATIONS):
    """K optimized on the family cost for one design, traceable - the family's
    :func:`jbeam.design.gains.solve_gain_traced` (the same L-BFGS, sensor scaling and
    penalty stages; padding stages of weight 0 skipped), on :func:`family_loss` of the
    stacked members ``ss`` (M, ...): one gain for every member. ``K0`` (n_max m, p)
    [V/V]. Returns (K (n_max m, p), loss, aux of :func:`family_loss`)."""
    return staged_gain(
        lambda K, w: family_loss(ss, K, tau, N, w, centres, patch_length,
                                 aggregate=aggregate, n_max=n_max),
        K0, family_gain_scale(ss, tau, weights), N, n_max, weights, stages, iterations)


def solve_family_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0=None, *,
                      centres=None, patch_length=None, aggregate: str = "mean",
                      n_max: int | None = None, stages=None, maxiter: int = 300):
    """K optimized on the family cost (host): SciPy L-BFGS-B on :func:`family_loss` in
    sensor-scaled variables (:func:`family_gain_scale`), the voltage-penalty weight
    raised in stages as :func:`jbeam.design.gains.solve_gain` does, from ``K0`` (default
    0, the open loop: stable on every member whose open loop is).

    The limit is a penalty here (on the gradient path's phases and periods, at
    ``weights.voltage_margin``); :func:`certify_family` checks it
    exactly on every member.

    Args:
        ss: stacked family model (M, ...) (:func:`family_state_space`).
        tau [s], N: the design's sampling; weights: the nominal's loss weights.
        K0: (N m, p) start [V/V]; centres, patch_length: for the overlap term.
        aggregate: ``"mean"`` or ``"worst"``.
        n_max: padded width (default N). stages: penalty weights (times
            ``weights.voltage_weight``; default :data:`jbeam.design.gains.PENALTY_STAGES`).
        maxiter: L-BFGS-B iterations per stage.

    Returns:
        (K (N m, p) [V/V], info dict: the family loss and terms at K, per stage loss).
    """
    stages = PENALTY_STAGES if stages is None else stages
    m, p = ss.B.shape[-1], ss.C.shape[-2]
    n_max = N if n_max is None else max(int(n_max), N)
    tau_j = jnp.asarray(tau, jnp.float64)
    c = np.asarray(family_gain_scale(ss, tau_j, weights))
    cen = jnp.asarray([0.0]) if centres is None else jnp.asarray(centres, jnp.float64)
    lp = jnp.asarray(1.0 if patch_length is None else patch_length, jnp.float64)
    z = (np.zeros((N * m, p)) if K0 is None else np.asarray(K0, float)[:N * m] / c).ravel()
    history = []
    for stage in stages:
        w = dataclasses.replace(weights, voltage_weight=weights.voltage_weight * stage)

        def fun(v, w=w):
            val, g = _scaled_family_value_and_grad(
                jnp.asarray(v), ss, jnp.asarray(c), tau_j, w, cen, lp,
                aggregate=aggregate, n_max=n_max, N=int(N))
            return float(val), np.asarray(g, dtype=float)

        res = minimize(fun, z, jac=True, method="L-BFGS-B",
                       options={"maxiter": maxiter, "maxcor": 20})
        z = res.x
        history.append({"stage": float(stage), "loss": float(res.fun),
                        "iterations": int(res.nit), "message": str(res.message)})
    K = z.reshape(N * m, p) * c
    loss, aux = family_gain_loss(ss, K, tau, N, weights, centres, patch_length,
                                 aggregate=aggregate, n_max=n_max)
    info = {"loss": float(loss), "stages": history,
            **{k: float(v) for k, v in aux.items() if k != "members"}}
    return K, info


# --- the beam as built: every member of a [robust] model family ------------------------


@dataclasses.dataclass(frozen=True)
class MemberCheck:
    """One member's checks of a gain (host side).

    Attributes:
        member: its index (0 = the nominal beam).
        label: the member and its perturbation (``"member 2 (face_modulus +10 %)"``).
        reduced: :class:`LoopCheck` on the member's reduced (design) model.
        full_order: :class:`LoopCheck` on its full-order model (None if not checked).
        reasons: the failed gates, each naming the member (empty when it passes).
    """

    member: int
    label: str
    reduced: LoopCheck
    full_order: LoopCheck | None
    reasons: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class FamilyCertificate:
    """One gain on every member of a model family (host side).

    Attributes:
        certified: every member passed every gate.
        reasons: the failed gates, one line each, naming the member and its perturbation.
        members: :class:`MemberCheck` of every member.
        aggregate: ``"mean"`` or ``"worst"``: how ``quadratic`` combines the members.
        quadratic: the members' phase-averaged costs (reduced model), aggregated
            (inf if a member is unstable).
        quadratic_full: the same on the full-order models (None if not checked).
        worst_peak_voltage: the largest worst-phase peak |u| [V] of any member and model.
        worst_member: the index of that member.
    """

    certified: bool
    reasons: tuple[str, ...]
    members: tuple[MemberCheck, ...]
    aggregate: str
    quadratic: float
    quadratic_full: float | None
    worst_peak_voltage: float
    worst_member: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def member_models(config: Config, family: Family, *, full_order: bool = True) -> list:
    """``[(reduced, full-order or None), ...]``: every member's models (host; member 0
    the nominal), to check many gains on one family without rebuilding them."""
    out = []
    for f in family.factors():
        cfg = member_config(config, jnp.asarray(f))
        assembly, _, ss = build_model(cfg)
        out.append((ss, full_order_state_space(cfg, assembly) if full_order else None))
    return out


def certify_family(config: Config, K, weights: LossWeights | None = None, *, family=None,
                   full_order: bool = True, phases: int = PHASES_CERTIFY,
                   models=None) -> FamilyCertificate:
    """Gate one gain on every member of a model family (SPEC §16, the beam as built).

    Every member (:mod:`jbeam.design.robust`) must pass, on its reduced model and (with
    ``full_order``) on its full-order FE model: Schur stability of the loop, the
    worst-phase peak voltage over ``phases`` arrival phases (``theta = 0`` included) and
    the whole response within ``weights.voltage_limit``, and the phase-averaged cost
    below that member's open loop; on the reduced model also a verified Lyapunov bound
    of the cost (:func:`jbeam.design.loop.loop_reasons`), as certification gates the
    nominal. Each reason names the member and its perturbation.

    Args:
        config: the nominal design (layout, tau, N; ``config.robust`` the family unless
            ``family`` is given).
        K: (N m, p) the gain [V/V] - one controller for every member.
        weights: loss weights (default :func:`calibrated_weights` of ``config``: the
            nominal's ``J_ref`` for every member).
        family: a :class:`jbeam.design.robust.Family` (default ``model_family(config.robust)``).
        full_order: also check every member's full-order model.
        phases: arrival phases of the voltage check.
        models: optional precomputed ``[(reduced, full or None), ...]`` per member.

    Raises:
        ConfigError: no family (every ``[robust]`` spread is 0 and none given).
    """
    family = family if family is not None else model_family(config.robust)
    if family is None:
        raise ConfigError("no model family: every [robust] spread is 0 (set one, e.g. "
                          "[robust].face_modulus = 0.1)")
    weights = weights or calibrated_weights(config)
    tau, N = float(config.control.tau), int(config.control.N)
    K = np.asarray(K, dtype=float)
    checks, reasons = [], []
    models = models if models is not None else member_models(config, family,
                                                             full_order=full_order)
    for i in range(family.size):
        label = family.describe(i)
        ss, full = models[i]
        red = check_loop(ss, tau, N, K, weights, phases=phases)
        why = loop_reasons(red, f"{red.states // 2}-mode model", weights, certificate=True,
                           below_open_loop=True, label=label)
        fo = None
        if full is not None:
            fo = check_loop(full, tau, N, K, weights, phases=phases)
            why += loop_reasons(fo, f"full-order model ({fo.states} states)", weights,
                                certificate=False, below_open_loop=True, label=label)
        checks.append(MemberCheck(member=i, label=label, reduced=red, full_order=fo,
                                  reasons=tuple(why)))
        reasons += why
    agg = np.mean if family.aggregate == "mean" else np.max
    q = agg([c.reduced.quadratic for c in checks])
    q_full = (None if any(c.full_order is None for c in checks)
              else float(agg([c.full_order.quadratic for c in checks])))
    peaks = [max([max(c.reduced.peak_voltage)]
                 + ([max(c.full_order.peak_voltage)] if c.full_order is not None else []))
             for c in checks]
    worst = int(np.argmax(peaks))
    return FamilyCertificate(certified=not reasons, reasons=tuple(reasons),
                             members=tuple(checks), aggregate=family.aggregate,
                             quadratic=float(q), quadratic_full=q_full,
                             worst_peak_voltage=float(peaks[worst]), worst_member=worst)
