"""One design problem: the base configuration, the cost's weights and references, the
design space and the gain route - and the one traced loss every search descends.

Every path from a configuration to a candidate or a certified design goes through a
:class:`DesignProblem`: ``jbeam design`` (:meth:`DesignProblem.certify`), ``jbeam optimize``
and its brute force (:meth:`DesignProblem.solve`, :meth:`DesignProblem.value_and_grad`),
sweeps, the reproduction and the experiments. A candidate is written as unconstrained
:class:`~jbeam.design.objective.DesignParams` (:meth:`params`, :meth:`at_layout`) and read
back as a :class:`~jbeam.config.Config` (:meth:`config`, :meth:`layout_config`) by one
encoder/decoder pair (:func:`~jbeam.design.objective.encode` /
:func:`~jbeam.design.objective.decode`).

The value a search descends is the value certification computes for the same design:
:meth:`loss` with the *deployed* gain K (optimized directly on the phase-averaged cost by
:mod:`jbeam.design.gains`) held fixed. At a K stationary for the cost the gradient in the
design variables with K held is the gradient of the optimized cost (the envelope
theorem), so no surrogate gain enters. The only difference from certification is the
voltage limit: a penalty on 32 arrival phases here, an exact constraint on 256 phases
over the whole response (reduced and full-order models) there.

The paper's route (poles -> G -> least-norm ``Gamma_N K = G``) stays available as
:meth:`loss` with ``K=None``; the LMI gain is one of the gain solver's starts in
:meth:`certify`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jbeam.compilation_cache import quick_jit
from jbeam.config import Config, element_centres, layout_cells
from jbeam.control.pof_design import designed_modes
from jbeam.design.certify import certify
from jbeam.design.gains import (
    LBFGS_ITERATIONS,
    PENALTY_STAGES,
    padded_stages,
    solve_gain_traced,
)
from jbeam.design.limit import solve_gain
from jbeam.design.objective import (
    DesignParams,
    DesignSpace,
    LossWeights,
    calibrated_weights,
    candidate_config,
    config_from_params,
    decode,
    default_space,
    design_loss,
    params_from_config,
)
from jbeam.design.references import discrete_layouts
from jbeam.design.robust import (
    family_design_loss,
    family_state_space,
    model_family,
    solve_family_gain_traced,
)
from jbeam.errors import DesignFailedError
from jbeam.model.modal import reference_start
from jbeam.model.statespace import build_state_space, design_models
from jbeam.pytree import pytree_dataclass

__all__ = ["DesignProblem", "stack", "take"]

#: designs per vmapped call of the batched entry points (one compilation per block)
DEFAULT_BLOCK = 8


def stack(items):
    """A list of pytrees -> one pytree with a leading batch axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def take(tree, i):
    """Member ``i`` of a batched pytree."""
    return jax.tree_util.tree_map(lambda a: a[i], tree)


@pytree_dataclass
class DesignProblem:
    """The design problem around ``base`` (a frozen pytree: pass it to jitted code).

    Attributes:
        base: the fixed part of every design (materials, mesh, patch length, tap,
            electronics, gain route ``base.control.gain``) and the reference design.
        weights: :class:`~jbeam.design.objective.LossWeights`, calibrated on ``base``
            (``tip_reference`` = its open-loop tip energy: one scale for every design).
        space: :class:`~jbeam.design.objective.DesignSpace` (tau bounds, designed modes,
            the padded width ``n_max``: N may be any integer ``<= n_max``).
        modal_start: the eigensolver's warm start for every candidate
            (:func:`jbeam.model.modal.reference_start` of the base: the same beam with a
            uniform core; None where the solver is not the dense iteration, or cold).
    """

    base: Config
    weights: LossWeights
    space: DesignSpace
    modal_start: Any = None

    # --- construction (host) -----------------------------------------------------------
    @classmethod
    def from_config(cls, base: Config, *, weights: LossWeights | None = None,
                    tau_bounds=None, n_max: int | None = None,
                    designed=None) -> DesignProblem:
        """The problem around ``base``: weights calibrated on it unless given, tau in
        ``tau_bounds`` (default ``[tau/4, 2 tau]``), N up to ``n_max`` (default its N)."""
        weights = weights if weights is not None else calibrated_weights(base)
        space = default_space(base, tau_bounds=tau_bounds, n_max=n_max, designed=designed)
        return cls(base=base, weights=weights, space=space,
                   modal_start=reference_start(base))

    @classmethod
    def for_config(cls, config: Config, *, weights: LossWeights | None = None,
                   ss=None) -> DesignProblem:
        """The problem of designing ``config`` as it is (``jbeam design``): N up to its
        own, tau fixed at its own, the designed modes those POF design moves at that tau
        (``[control] designed_modes`` if set). ``ss``: its reduced model if built."""
        tau = float(config.control.tau)
        dm = getattr(config.control, "designed_modes", None)
        if dm is not None:
            designed = tuple(int(i) - 1 for i in dm)
        else:
            ss = ss if ss is not None else build_state_space(config)
            designed = tuple(int(i) for i in np.flatnonzero(designed_modes(ss, tau)))
        if not designed:
            raise DesignFailedError(f"no mode can be designed at tau = {tau:g} s (none is "
                                    "coupled, underdamped and slow enough to control)")
        return cls.from_config(config, weights=weights, tau_bounds=(tau, tau),
                               designed=designed)

    @staticmethod
    def deployed(config: Config) -> Config:
        """``config`` on the deployed gain route - K optimized directly on the cost
        (``gain = "optimal"``, no LQ refinement of an LMI gain): the one gain policy of
        every search's candidates and of the brute force."""
        return dataclasses.replace(config, control=dataclasses.replace(
            config.control, gain="optimal", refine_steps=0))

    @staticmethod
    def models(config: Config, *, full_order: bool = True):
        """The ``(reduced, full-order or None)`` state spaces ``config`` is solved and
        certified on (:func:`jbeam.model.statespace.design_models`)."""
        return design_models(config, full_order=full_order)

    def gain(self, config: Config, K0=None, *, models=None):
        """The deployed gain of ``config`` alone, on this problem's weights: optimized on
        the cost from ``K0`` (default K = 0), then held to the exact limit on the models
        (default ``config``'s reduced model only; pass ``(ss, full)`` to hold both).
        No certificate (that is :meth:`certify`). Returns ``(K (N m, p) [V/V], info)``."""
        ss, full = models if models is not None else self.models(config, full_order=False)
        return solve_gain(ss, float(config.control.tau), int(config.control.N),
                          self.weights, K0, centres=np.asarray(config.patches.centres),
                          patch_length=float(config.patches.length),
                          n_max=self.space.n_max, full=full)

    def layout(self, actuators, sensors, config: Config | None = None) -> Config:
        """``config`` (default the base) with the patches on the given 1-based cells of
        the layout grid (:attr:`cells`: the elements for element-sized patches), at their
        mid-points (:meth:`layout_config` keeps a search's tau and poles; this keeps
        ``config``'s)."""
        config = config if config is not None else self.base
        beam, n = self.base.beam, self._cells_or_raise()
        return dataclasses.replace(config, patches=dataclasses.replace(
            config.patches, actuator_centres=element_centres(beam, actuators, n_cells=n),
            sensor_centres=element_centres(beam, sensors, n_cells=n)))

    def with_weights(self, **changes) -> DesignProblem:
        """The same problem with some weights changed (e.g. a voltage-penalty
        continuation); no recompilation - the weights are traced leaves."""
        return dataclasses.replace(self, weights=dataclasses.replace(self.weights, **changes))

    # --- the one traced loss -------------------------------------------------------------
    def loss(self, params: DesignParams, N=None, K=None):
        """``(loss, terms)`` of one design (traceable, differentiable in ``params``).

        Args:
            params: :class:`~jbeam.design.objective.DesignParams`.
            N: sub-intervals, a traced integer ``<= space.n_max`` (default the base's).
            K: (n_max m, p) deployed gain [V/V], held (gradient stopped: the envelope
                theorem). None: the paper's least-norm surrogate of G at the poles.
        """
        family = self.family
        if family is not None:
            return family_design_loss(params, self.base, self.weights, family,
                                      space=self.space, N=N, K=K)
        return design_loss(params, self.base, self.weights, space=self.space, N=N, K=K,
                           modal_start=self.modal_start)

    # --- encoder / decoder ----------------------------------------------------------------
    def params(self, config: Config | None = None) -> DesignParams:
        """The unconstrained parameters of ``config`` (default the base) (host)."""
        return params_from_config(config if config is not None else self.base, self.space)

    def config(self, params: DesignParams, N: int | None = None) -> Config:
        """The :class:`~jbeam.config.Config` that ``params`` (and N) encode."""
        return config_from_params(params, self.base, self.space, N=N)

    def decode(self, params: DesignParams):
        """(patches, tau [s], damping fraction, frequency ratio) of ``params``."""
        return decode(params, self.base, self.space)

    def build(self, params: DesignParams):
        """The one path from ``params`` to a candidate's model (traceable):
        ``(config, reduced StateSpace, centres [m])`` - the decoded patches and tau on the
        base (:func:`~jbeam.design.objective.candidate_config`), the model built from the
        problem's eigensolver warm start (:attr:`modal_start`)."""
        config, centres, _, _ = candidate_config(params, self.base, self.space)
        return config, build_state_space(config, modal_start=self.modal_start), centres

    @property
    def element_sized(self) -> bool:
        """Patches exactly one element long: a discrete layout is meaningful."""
        l = float(self.base.beam.element_length)
        return abs(float(self.base.patches.length) - l) <= 1e-9 * l

    @property
    def family(self):
        """The ``[robust]`` model family of the base (:func:`~jbeam.design.robust.model_family`;
        None when every spread is 0). With a family every score of a design - the loss,
        its gradient, the batched gain solve - is the family's: one gain on every member,
        the members' costs aggregated (``[robust] aggregate``: mean or worst), each
        member's voltage penalty at full weight; certification gates every member."""
        return model_family(self.base.robust)

    @property
    def lmi_route(self) -> bool:
        """The paper's gain route (``[control] gain = "lmi"``): a design is scored by the
        least-norm surrogate of its injection gain G at the poles (differentiable in the
        poles: :meth:`solve` and :meth:`value_and_grad` give that loss, and no gain), and
        the POF LMI is solved in cvxpy at the fixed points that certification takes.
        Otherwise the deployed gain: K optimized on the cost."""
        return str(self.base.control.gain) == "lmi"

    @property
    def cells(self) -> int:
        """Cells of the discrete layout grid (:func:`~jbeam.config.layout_cells`): the
        elements for element-sized patches; patch-long cells whose edges lie on the FE
        mesh where the patch is a whole fraction of the beam (8 cells of 25 mm on the
        paper's beam at 64 elements); 0 where there is no such grid."""
        return layout_cells(self.base.beam, float(self.base.patches.length))

    def _cells_or_raise(self) -> int:
        n = self.cells
        if not n:
            raise ValueError(
                f"patch length {float(self.base.patches.length):g} m on a "
                f"{float(self.base.beam.length):g} m beam of {self.base.beam.n_elements} "
                "elements: no discrete layout grid (the beam must divide into a whole "
                "number of patch-long cells, each a whole number of elements)")
        return n

    def layouts(self) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
        """Every discrete layout (1-based actuator and sensor cells of :attr:`cells`, no
        cell shared)."""
        p = self.base.patches
        return list(discrete_layouts(self._cells_or_raise(), p.n_actuators, p.n_sensors))

    def at_layout(self, params: DesignParams, actuators, sensors) -> DesignParams:
        """``params`` with the centres moved to the mid-points of 1-based cells of
        :attr:`cells` (the elements for element-sized patches)."""
        c = float(self.base.beam.length) / self._cells_or_raise()
        return self.at_centres(params, (np.asarray(actuators) - 0.5) * c,
                               (np.asarray(sensors) - 0.5) * c)

    def at_centres(self, params: DesignParams, actuator_centres, sensor_centres):
        """``params`` with the patch centres moved to the given ones [m] (host)."""
        base = self.base
        lp = float(base.patches.length)
        lo, hi = lp / 2, float(base.beam.length) - lp / 2
        raw = lambda x: jnp.asarray([np.log(f) - np.log1p(-f) for f in np.clip(
            (np.asarray(x, dtype=float) - lo) / (hi - lo), 1e-12, 1 - 1e-12)])
        return dataclasses.replace(params, actuator=raw(actuator_centres),
                                   sensor=raw(sensor_centres))

    def layout_config(self, params: DesignParams, actuators, sensors,
                      N: int | None = None) -> Config:
        """The configuration of a discrete layout at ``params``' tau (and poles): centres
        exactly on the cells' mid-points (:func:`~jbeam.config.element_centres`, not
        through the squashing's round-off): a patch left in its cell keeps the input's
        value, and best.toml reads as typed."""
        cfg = self.config(self.at_layout(params, actuators, sensors), N=N)
        return self.layout(actuators, sensors, cfg)

    # --- batched evaluation (host wrappers of module-level jits) -------------------------
    def solve(self, params: DesignParams, N, K0=None, *, stages=PENALTY_STAGES,
              block: int = DEFAULT_BLOCK):
        """Each design's deployed gain and its loss, for a batch of designs.

        Args:
            params: batched ``DesignParams`` (leading axis B); N: (B,) ints.
            K0: (B, n_max m, p) start gains [V/V] (None: zeros, the open loop).
            stages: voltage-penalty stage weights of the gain solver.
            block: designs per vmapped call.

        Returns:
            (loss (B,), K (B, n_max m, p)) as NumPy arrays: the loss the gain gives
            (before the exact-limit polish that certification adds). On the LMI route
            (:attr:`lmi_route`): the surrogate's loss and zero gains (none is solved).
        """
        m, p = self.base.patches.n_actuators, self.base.patches.n_sensors
        n = int(np.shape(N)[0])
        if self.lmi_route:                 # the surrogate's loss; no gain is optimized
            loss = _in_blocks(lambda pb, nb: _batched_surrogate_loss(self, pb, nb), block,
                              params, N)
            return np.asarray(loss), np.zeros((n, self.space.n_max * m, p))
        K0 = jnp.zeros((n, self.space.n_max * m, p)) if K0 is None else jnp.asarray(K0)
        st = padded_stages(stages)
        loss, K = _in_blocks(lambda pb, nb, kb: _batched_solve(self, pb, nb, kb, st),
                             block, params, N, K0)
        return np.asarray(loss), np.asarray(K)

    def value_and_grad(self, params: DesignParams, N, K, *, block: int = DEFAULT_BLOCK):
        """``(loss (B,), grad)`` at the held gains K (B, n_max m, p): the gradient of the
        optimized cost in the design variables (envelope theorem; exact at a stationary
        K). On the LMI route (:attr:`lmi_route`) K is not read: the surrogate's
        :meth:`surrogate_value_and_grad`, whose gradient reaches the poles too."""
        if self.lmi_route:
            return self.surrogate_value_and_grad(params, N, block=block)
        loss, g = _in_blocks(lambda pb, nb, kb: _batched_envelope(self, pb, nb, kb),
                             block, params, N, K)
        return np.asarray(loss), g

    def surrogate_value_and_grad(self, params: DesignParams, N, *,
                                 block: int = DEFAULT_BLOCK):
        """``(loss (B,), grad)`` on the paper's route (least-norm surrogate gain of G at
        the trained poles) - for studies of that route; not what is deployed."""
        loss, g = _in_blocks(lambda pb, nb: _batched_surrogate(self, pb, nb), block,
                             params, N)
        return np.asarray(loss), g

    # --- certification (host) --------------------------------------------------------------
    def certify(self, config: Config, K=None, *, routes=None, designed="space", **kwargs):
        """Certify ``config`` on this problem's scale (its weights and padded width):
        :func:`jbeam.design.certify.certify`. ``K`` (N m, p or padded) is a start of the
        gain solver (the optimizer's); ``routes`` the solver's starts to try (default
        all: the given one, K = 0, the LMI gain); ``designed`` the modes the LMI start
        moves: ``"space"`` (the problem's), None (``config``'s own at its tau, as a sweep
        of many tau evaluates them) or 0-based indices. Other keywords go to ``certify``.
        """
        if routes is None:
            routes = ("given", "zero", "lmi")
        if isinstance(designed, str) and designed == "space":
            designed = list(self.space.designed)
        return certify(config, self.weights, designed=designed, n_max=self.space.n_max,
                       gain_start=K, gain_routes=tuple(routes), **kwargs)


# --- module-level compiled kernels (one compilation per block size and problem
#     structure; the problem's numbers are traced arguments) --------------------------------

def _solved_one(problem: DesignProblem, params, N, K0, stages):
    family = problem.family
    if family is not None:                 # one gain on every member of the family
        config, centres, _, _ = candidate_config(params, problem.base, problem.space)
        K, loss, _ = solve_family_gain_traced(
            family_state_space(config, family), config.control.tau, N, problem.weights, K0,
            centres, config.patches.length, problem.space.n_max, stages,
            aggregate=family.aggregate)
        return loss, K
    config, ss, centres = problem.build(params)
    K, loss, _ = solve_gain_traced(ss, config.control.tau, N, problem.weights, K0, centres,
                                    config.patches.length, problem.space.n_max, stages,
                                    LBFGS_ITERATIONS)
    return loss, K


_batched_solve = jax.jit(jax.vmap(_solved_one, in_axes=(None, 0, 0, 0, None)))
# the quick options (compilation_cache.QUICK_COMPILE): the gradient phase calls it once a
# step, so its compilation is its cost - 9.8 s at XLA's defaults, 4.9 s with them, on the
# paper's beam at block 8 (2 cores; 1.9 -> 4.7 ms a call warm). This vmapped gradient is
# where the slow placement-study test hung five times (0 % CPU, waiting on its result):
# that was jaxlib 0.10's LAPACK deadlock (README, Troubleshooting; pyproject excludes it)
_batched_envelope = quick_jit(jax.vmap(
    jax.value_and_grad(lambda pr, p, n, k: pr.loss(p, n, k)[0], argnums=1),
    in_axes=(None, 0, 0, 0)))
_batched_surrogate_loss = jax.jit(jax.vmap(lambda pr, p, n: pr.loss(p, n)[0],
                                           in_axes=(None, 0, 0)))
_batched_surrogate = jax.jit(jax.vmap(
    jax.value_and_grad(lambda pr, p, n: pr.loss(p, n)[0], argnums=1), in_axes=(None, 0, 0)))


def _in_blocks(fn, block: int, params, N, *rest):
    """``fn`` over any batch in blocks of ``block`` (the last one padded by repeating
    its final design, so one compilation serves every batch size); outputs joined."""
    n = int(np.shape(N)[0])
    pad = (-n) % block
    ext = lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
    params = jax.tree_util.tree_map(ext, params)
    N = np.concatenate([N, np.repeat(N[-1:], pad)]) if pad else np.asarray(N)
    rest = [ext(jnp.asarray(r)) for r in rest]
    outs = []
    for i in range(0, n + pad, block):
        sl_ = slice(i, i + block)
        outs.append(fn(jax.tree_util.tree_map(lambda a: a[sl_], params),
                       jnp.asarray(N[sl_]), *[r[sl_] for r in rest]))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:n], *outs)
