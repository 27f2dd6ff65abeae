"""The outer optimiser: gradients on placement and poles, the LMI at fixed points (SPEC §10).

Stages run over ``N in {nu, ..., N_max}`` (one compilation of
``jax.jit(jax.value_and_grad(design_loss))`` per N). Each stage runs optax (Adam by
default) on :class:`~jbeam.objective.DesignParams` - patch centres squashed into their
bounds and per-mode damping targets - starting from the best design so far. At the end
of every stage (a *fixed point*) the patches are snapped to the nearest discrete layout,
the poles are placed robustly, the LMI is solved in cvxpy, and the design is re-evaluated
exactly with the certified K; both the surrogate and the certified numbers are recorded.

Long runs never lose work: a checkpoint (parameters, optimiser state, history, stage,
step, fixed points) is written atomically every ``checkpoint_every`` steps and at every
stage end; ``resume=True`` continues from it to the same result an uninterrupted run
reaches. A NaN or inf loss or gradient stops the run cleanly with the best design so far.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import pickle
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg as sl

from jbeam.config import Config, Patches
from jbeam.design import design_pof
from jbeam.discretise import sampled_systems, zoh
from jbeam.errors import JBeamError
from jbeam.evaluate import closed_loop_results
from jbeam.objective import (
    DesignParams,
    LossWeights,
    calibrated_weights,
    closed_loop_loss,
    config_from_params,
    design_loss,
    params_from_config,
)
from jbeam.statespace import StateSpace, build_state_space

__all__ = ["OptimiseSettings", "optimise", "snap_layout", "certify", "lqr_bound",
           "optimal_pof_gain", "discrete_layouts", "layout_params", "exhaustive_search",
           "optimise_to_json", "snap_patches"]


@dataclasses.dataclass(frozen=True)
class OptimiseSettings:
    """Settings of :func:`optimise`.

    Attributes:
        steps: Adam steps per N stage.
        learning_rate: Adam step size (on the unconstrained parameters).
        n_max: largest N searched (N runs over nu..n_max); None = the base design's N.
        checkpoint_every: steps between checkpoints.
        smoothing_fraction: patch-edge smoothing sigma as a fraction of the element
            length, so gradients do not vanish (0.25 by default).
        certify_periods: tau periods simulated for the certified metrics.
    """

    steps: int = 30
    learning_rate: float = 0.05
    n_max: int | None = None
    checkpoint_every: int = 10
    smoothing_fraction: float = 0.25
    certify_periods: int = 2000

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"steps={self.steps}: must be >= 1")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate}: must be > 0")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every={self.checkpoint_every}: must be >= 1")


def _optax_promotion():
    """optax mixes its int32 step count with floats; allow that even under strict
    dtype promotion (which the tests turn on to catch float32 leaks in jbeam itself)."""
    return jax.numpy_dtype_promotion("standard")


def _to_numpy(tree):
    return jax.tree_util.tree_map(lambda a: np.asarray(a), tree)


def _save_atomic(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("wb") as fh:
        pickle.dump(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def snap_layout(centres, n_elements: int, length: float) -> list[int]:
    """Nearest discrete layout: 1-based distinct elements, assigned greedily by distance."""
    l = length / n_elements
    mids = (np.arange(n_elements) + 0.5) * l
    centres = np.asarray(centres, dtype=float)
    cost = np.abs(centres[:, None] - mids[None, :])
    taken, out = set(), [0] * len(centres)
    for flat in np.argsort(cost, axis=None):
        i, e = divmod(int(flat), n_elements)
        if out[i] == 0 and e not in taken:
            out[i] = e + 1
            taken.add(e)
        if all(out):
            break
    return out


def snap_patches(patches: Patches, beam) -> tuple[list[int], list[int]]:
    """(actuator elements, sensor elements) of the nearest discrete layout: one joint
    :func:`snap_layout` of all patches, so no two patches share an element."""
    act = np.asarray(patches.actuator_centres, dtype=float)
    both = snap_layout(np.concatenate([act, np.asarray(patches.sensor_centres, dtype=float)]),
                       beam.n_elements, float(beam.length))
    return both[:act.size], both[act.size:]


def layout_params(base: Config, actuators, sensors, damping=None) -> DesignParams:
    """DesignParams of a discrete layout (element numbers), targets of ``base``."""
    p = Patches.from_elements(base.beam, actuators, sensors, base.patches.length)
    cfg = dataclasses.replace(base, patches=dataclasses.replace(
        p, smoothing=base.patches.smoothing))
    params = params_from_config(cfg)
    return params if damping is None else dataclasses.replace(params, damping=damping)


def discrete_layouts(n_elements: int, m: int = 2, p: int = 2):
    """Every placement of m actuators and p sensors on distinct elements (unordered)."""
    for act in itertools.combinations(range(1, n_elements + 1), m):
        rest = [e for e in range(1, n_elements + 1) if e not in act]
        for sen in itertools.combinations(rest, p):
            yield list(act), list(sen)


def certify(base: Config, actuators, sensors, target_damping, N: int,
            weights: LossWeights, *, periods: int = 2000) -> dict:
    """Fixed point: the discrete layout, G, the LMI K, exact re-evaluation (host).

    G is placed both robustly (``place_poles``) and by the parametric route with the
    gradient path's free vectors; each is certified by the LMI and re-evaluated with the
    certified K; the better certified design is reported, with both losses.
    """
    patches = Patches.from_elements(base.beam, actuators, sensors, base.patches.length)
    cfg = dataclasses.replace(base, patches=patches,
                              control=dataclasses.replace(base.control, N=N,
                                                          target_damping=np.asarray(
                                                              target_damping)))
    ss = build_state_space(cfg)
    tau = float(cfg.control.tau)
    out = {"actuators": list(map(int, actuators)), "sensors": list(map(int, sensors)),
           "actuator_centres_m": np.asarray(patches.actuator_centres).tolist(),
           "sensor_centres_m": np.asarray(patches.sensor_centres).tolist(),
           "target_damping": np.asarray(target_damping).tolist(), "N": int(N), "tau": tau}
    sy = sampled_systems(ss.A, ss.B, tau, N)
    routes = {}
    for gain in ("robust", "parametric"):
        try:
            d = design_pof(ss, tau, N, np.asarray(target_damping), gain=gain)
        except JBeamError as exc:
            routes[gain] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            continue
        loss, aux = closed_loop_loss(ss, sy, jnp.asarray(d.K), weights)
        routes[gain] = {"ok": True, "design": d, "loss": float(loss),
                        "terms": {k: float(v) for k, v in aux.items()}}
    ok = {g: r for g, r in routes.items() if r["ok"]}
    out["certified_loss_by_G"] = {g: r.get("loss") for g, r in routes.items()}
    if not ok:
        return {**out, "ok": False, "error": "; ".join(r["error"] for r in routes.values())}
    gain = min(ok, key=lambda g: ok[g]["loss"])
    d = ok[gain]["design"]
    res, _ = closed_loop_results(d, n_periods=periods, r0=float(weights.r0))
    return {**out, "ok": True, "G_route": gain, "certified_loss": ok[gain]["loss"],
            "certified_terms": ok[gain]["terms"],
            "rho_K": d.lmi.rho_K, "norm_K": d.lmi.norm_K, "lmi_status": d.lmi.status,
            "settle_s": res["settle_s"]["K"], "peak_u_V": res["peak_u_K"],
            "peak_y_V": res["peak_y"]["K"], "r0": float(weights.r0)}


def optimise(base: Config, *, weights: LossWeights | None = None,
             settings: OptimiseSettings = OptimiseSettings(), out: str | Path | None = None,
             resume: bool = False, progress: bool = True, _stop_after: int | None = None
             ) -> dict:
    """Gradient design of placement and damping targets over N stages (see module doc).

    Args:
        base: the starting design (the paper's by default in the CLI).
        weights: loss weights; ``tip_reference`` is calibrated on ``base`` if left 1.0.
        settings: :class:`OptimiseSettings`.
        out: directory for ``checkpoint.pkl`` (None: no checkpoints).
        resume: continue from ``out/checkpoint.pkl``.
        progress: print a progress bar to stderr.

    Returns:
        dict with ``best`` (certified), ``fixed_points``, ``history``, ``stopped``.
    """
    l = float(base.beam.length) / base.beam.n_elements
    base = dataclasses.replace(base, patches=dataclasses.replace(
        base.patches, smoothing=settings.smoothing_fraction * l))
    if weights is None or float(weights.tip_reference) == 1.0:
        weights = calibrated_weights(base, weights)
    nu = design_pof(build_state_space(base), float(base.control.tau), base.control.N,
                    np.asarray(base.control.target_damping)).nu
    n_max = settings.n_max if settings.n_max is not None else base.control.N
    if n_max < nu:
        raise ValueError(f"n_max={n_max}: must be >= the controllability index nu={nu}")
    stages = list(range(nu, n_max + 1))
    ckpt = Path(out) / "checkpoint.pkl" if out is not None else None
    if ckpt is not None:
        ckpt.parent.mkdir(parents=True, exist_ok=True)
    optimiser = optax.adam(settings.learning_rate)

    state = None
    if resume:
        if ckpt is None or not ckpt.exists():
            raise JBeamError(f"--resume: no checkpoint at {ckpt}")
        with ckpt.open("rb") as fh:
            state = pickle.load(fh)
        if state["stages"] != stages or state["steps"] != settings.steps:
            raise JBeamError("--resume: the checkpoint was written with other stages/steps "
                             f"({state['stages']}, {state['steps']} steps)")
    if state is None:
        p0 = _to_numpy(params_from_config(base))
        state = {"stages": stages, "steps": settings.steps, "stage": 0, "step": 0,
                 "params": p0, "opt_state": None, "history": {}, "fixed_points": [],
                 "best_params": p0, "best_loss": np.inf, "stopped": None,
                 "rng": np.random.default_rng(0).bit_generator.state, "evaluations": 0}

    steps_done_total = 0
    while state["stage"] < len(stages) and state["stopped"] is None:
        N = stages[state["stage"]]
        cfg_N = dataclasses.replace(base, control=dataclasses.replace(base.control, N=N))
        vg = jax.jit(jax.value_and_grad(lambda prm: design_loss(prm, cfg_N, weights)[0]))
        params = jax.tree_util.tree_map(jnp.asarray, state["params"])
        with _optax_promotion():
            opt_state = (optimiser.init(params) if state["opt_state"] is None
                         else jax.tree_util.tree_map(jnp.asarray, state["opt_state"]))
        hist = state["history"].setdefault(f"N={N}", [])
        while state["step"] < settings.steps:
            loss, grad = vg(params)
            state["evaluations"] += 1
            loss = float(loss)
            finite = np.isfinite(loss) and all(
                np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grad))
            if not finite:
                state["stopped"] = (f"non-finite loss or gradient at N={N}, step "
                                    f"{state['step']} (loss={loss}); kept the best design")
                break
            hist.append(loss)
            if loss < state["best_loss"]:
                state["best_loss"], state["best_params"] = loss, _to_numpy(params)
            with _optax_promotion():
                updates, opt_state = optimiser.update(grad, opt_state, params)
                params = optax.apply_updates(params, updates)
            state["step"] += 1
            steps_done_total += 1
            state["params"], state["opt_state"] = _to_numpy(params), _to_numpy(opt_state)
            if progress:
                _bar(state, stages, settings.steps, loss)
            if ckpt is not None and state["step"] % settings.checkpoint_every == 0:
                _save_atomic(ckpt, state)
            if _stop_after is not None and steps_done_total >= _stop_after:
                return {"interrupted": True}
        if state["stopped"] is None or not state["fixed_points"]:
            # fixed point: the end of the stage, or the best design so far on a stop
            src = state["params"] if state["stopped"] is None else state["best_params"]
            state["fixed_points"].append(_fixed_point(src, cfg_N, base, N, weights,
                                                      settings, hist))
        if state["stopped"] is None:
            state["stage"] += 1
            state["step"] = 0
            state["opt_state"] = None
            state["params"] = state["best_params"]
        if ckpt is not None:
            _save_atomic(ckpt, state)
    if progress:
        print(file=sys.stderr)
    ok = [fp for fp in state["fixed_points"] if fp.get("ok")]
    best = min(ok, key=lambda fp: fp["certified_loss"]) if ok else None
    return {"best": best, "fixed_points": state["fixed_points"], "history": state["history"],
            "stopped": state["stopped"], "stages": stages, "nu": int(nu),
            "evaluations": int(state["evaluations"]), "best_surrogate_loss":
            float(state["best_loss"]), "weights": {
                k: (float(v) if not isinstance(v, int) else v)
                for k, v in dataclasses.asdict(weights).items()}}


def _fixed_point(params, cfg_N, base, N, weights, settings, hist) -> dict:
    phys = config_from_params(jax.tree_util.tree_map(jnp.asarray, params), cfg_N)
    act, sen = snap_patches(phys.patches, base.beam)
    fp = certify(base, act, sen, np.asarray(phys.control.target_damping), N, weights,
                 periods=settings.certify_periods)
    fp["surrogate_loss"] = hist[-1] if hist else None
    fp["surrogate_centres_m"] = {"actuators": np.asarray(phys.patches.actuator_centres).tolist(),
                                 "sensors": np.asarray(phys.patches.sensor_centres).tolist()}
    return fp


def _bar(state, stages, steps, loss) -> None:
    done = state["stage"] * steps + state["step"]
    total = len(stages) * steps
    width = 30
    fill = int(width * done / total)
    print(f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{total} "
          f"N={stages[min(state['stage'], len(stages) - 1)]} loss={loss:.5g}", end="",
          file=sys.stderr, flush=True)


# --- reference controllers ---------------------------------------------------------

def lqr_bound(ss: StateSpace, tau: float, N: int, weights: LossWeights) -> float:
    """Full-state LQR on the delta system with the loss's quadratic weights (host).

    The cost per Delta step is the loss's tip and effort terms on the same grid
    (``substeps`` points per Delta, u held), so ``x0^T P x0`` from the discrete Riccati
    equation bounds the quadratic part (tip + effort) of any POF design from below.
    """
    n, m = np.shape(ss.B)
    s = weights.substeps
    Delta = tau / N
    delta = Delta / s
    Phi_d, Gam_d = (np.asarray(a) for a in zoh(ss.A, ss.B, delta))
    Phi, Gam = (np.asarray(a) for a in zoh(ss.A, ss.B, Delta))
    Qt = np.asarray(ss.C_tip).T @ np.asarray(ss.C_tip) / float(weights.tip_reference)
    Qd, Sd, Rd = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, m))
    Tq, Gq = np.eye(n), np.zeros((n, m))
    for _ in range(s):
        Qd += delta * Tq.T @ Qt @ Tq
        Sd += delta * Tq.T @ Qt @ Gq
        Rd += delta * Gq.T @ Qt @ Gq
        Tq, Gq = Phi_d @ Tq, Phi_d @ Gq + Gam_d
    Rd += float(weights.effort_weight) / (float(weights.voltage_limit) ** 2 * tau) \
        * Delta * np.eye(m)
    P = sl.solve_discrete_are(Phi, Gam, Qd, Rd, s=Sd)
    x0 = np.asarray(ss.E)[:, 0] * float(weights.r0)
    return float(x0 @ P @ x0)


def optimal_pof_gain(ss: StateSpace, tau: float, N: int, weights: LossWeights, K0, *,
                     steps: int = 300, learning_rate: float = 0.02) -> tuple[np.ndarray, list]:
    """LQ-optimal periodic output feedback by gradient directly on K (Varga & Pieters,
    Automatica 34 (1998) 477-481; cf. PeriodicSystems.jl ``pdlqofc``), on jbeam's loss.

    K is optimised in units of ``scale = max|K0|`` with Adam, from ``K0``.
    """
    sy = sampled_systems(ss.A, ss.B, tau, N)
    scale = float(np.max(np.abs(K0))) or 1.0
    f = jax.jit(jax.value_and_grad(
        lambda Kt: closed_loop_loss(ss, sy, Kt * scale, weights)[0]))
    opt = optax.adam(learning_rate)
    Kt = jnp.asarray(K0) / scale
    with _optax_promotion():
        st = opt.init(Kt)
    best, best_K, hist = np.inf, np.asarray(K0), []
    for _ in range(steps):
        loss, g = f(Kt)
        loss = float(loss)
        if not np.isfinite(loss):
            break
        hist.append(loss)
        if loss < best:
            best, best_K = loss, np.asarray(Kt) * scale
        with _optax_promotion():
            up, st = opt.update(g, st, Kt)
            Kt = optax.apply_updates(Kt, up)
    return best_K, hist




def exhaustive_search(base: Config, weights: LossWeights, *, N: int | None = None) -> dict:
    """The surrogate loss of every discrete placement of the base's actuator and sensor
    counts on its mesh, at its damping targets (batched through :mod:`jbeam.sweep`).

    Returns ``{"layouts": [(act, sen), ...], "loss": (L,), "order": (L,)}``, sorted
    ascending by ``order``.
    """
    from jbeam.sweep import evaluate_designs

    exact = dataclasses.replace(base, patches=dataclasses.replace(base.patches, smoothing=0.0))
    if N is not None:
        exact = dataclasses.replace(exact, control=dataclasses.replace(exact.control, N=N))
    layouts = list(discrete_layouts(base.beam.n_elements, base.patches.n_actuators,
                                    base.patches.n_sensors))
    params = [layout_params(exact, a, s) for a, s in layouts]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *params)
    out = evaluate_designs(batch, exact, weights)
    loss = np.where(np.isfinite(out["loss"]), out["loss"], np.inf)
    return {"layouts": layouts, "loss": loss, "order": np.argsort(loss), "terms": out}


def optimise_to_json(base: Config, out: Path, *, settings: OptimiseSettings,
                     resume: bool = False, progress: bool = True) -> Path:
    """``jbeam optimize``: run :func:`optimise`, the exhaustive check, write JSON + PNGs."""
    from jbeam.plots import plot_history, plot_layout

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = optimise(base, settings=settings, out=out, resume=resume, progress=progress)
    weights = LossWeights(**{k: v for k, v in res["weights"].items()})
    ex = exhaustive_search(base, weights)
    i0 = int(ex["order"][0])
    act, sen = ex["layouts"][i0]
    base_act, base_sen = (sorted(e) for e in snap_patches(base.patches, base.beam))
    keys = [(tuple(a), tuple(s)) for a, s in ex["layouts"]]
    rank = {keys[int(j)]: k + 1 for k, j in enumerate(ex["order"])}
    base_key = (tuple(base_act), tuple(base_sen))
    N0 = base.control.N
    exhaustive = {
        "n_layouts": len(ex["layouts"]), "N": int(N0),
        "best": {"actuators": act, "sensors": sen, "surrogate_loss": float(ex["loss"][i0]),
                 "certified": certify(base, act, sen, np.asarray(base.control.target_damping),
                                      N0, weights, periods=settings.certify_periods)},
        "base_layout": {"actuators": base_act, "sensors": base_sen,
                        "rank": rank[base_key],
                        "surrogate_loss": float(ex["loss"][keys.index(base_key)])},
    }
    result = {**res, "exhaustive": exhaustive}
    path = out / "optimize.json"
    path.write_text(json.dumps(result, indent=1, default=_json_default))
    plot_history(res["history"], out / "optimize_history.png")
    lp = float(base.patches.length)
    layouts = {"base": (np.asarray(base.patches.actuator_centres),
                        np.asarray(base.patches.sensor_centres)),
               "exhaustive best": (np.asarray(exhaustive["best"]["certified"]
                                              ["actuator_centres_m"]),
                                   np.asarray(exhaustive["best"]["certified"]
                                              ["sensor_centres_m"]))}
    if res["best"] is not None:
        layouts["optimised"] = (np.asarray(res["best"]["actuator_centres_m"]),
                                np.asarray(res["best"]["sensor_centres_m"]))
    plot_layout(float(base.beam.length), base.beam.n_elements, layouts,
                out / "optimize_layout.png", lp)
    return path


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
