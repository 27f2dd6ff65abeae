"""python-control objects of the plant, the certified POF gain and the loop, lifted to tau.

python-control is an optional extra (``pip install 'jbeam[interop]'``); it is imported
only when a function here is called.

Conventions (SPEC §7, §8, §14): the modal state is ``x = (g, gdot)``; the plant's inputs are
the actuator voltages ``u`` [V] (m) and a transverse tip force ``f`` [N]; its outputs the
sensor voltages ``y`` [V] (p) and the tip displacement ``w_tip`` [m]. A tip impulse
``r0`` [N s] is the initial state ``x(0+) = E r0`` (``X0`` of python-control's
``initial_response``); a half-sine tap of duration T leaves :meth:`PofPlant.tap_state`
instead (every certificate names its tap: ``impulse_Ns``, ``tap_duration_s``). The POF
law holds ``u = K_l y(k tau) + v_l`` on sub-interval ``l``
(``[k tau + l Delta, k tau + (l + 1) Delta)``, ``Delta = tau / N``) of period ``k``, with
``K = [K_0; ...; K_{N-1}]`` (N m x p, V/V) and ``v`` an external voltage (zero for the
loop as designed).

**Why lifted.** The loop is periodic, not time-invariant, at the Delta rate (the gain
block changes every Delta and the sensors are read once per tau). Over one period it is
time-invariant, so every model here is a discrete python-control ``StateSpace`` with
``dt = tau`` whose signals are *lifted*: one entry per sub-interval or grid point of the
period. Index ``l m + j`` is actuator ``j`` on sub-interval ``l``:

- inputs ``v[l m + j]`` [V]: the extra voltage of the closed loop (``u[l m + j]`` for the
  open-loop plant);
- outputs ``y[j]`` [V]: the sensor samples ``y_j(k tau)`` the controller reads;
  ``u[l m + j]`` [V]: the held actuator voltages of period k (closed loop only);
  ``w_tip`` [m]: the tip at ``t = k tau`` (tau-rate model, ``substeps=None``), or
  ``w_tip[i]``, ``i = 0 .. N s - 1``: the tip at ``t = k tau + i Delta / s`` (fine-grid
  model, ``substeps=s``) - the intersample response the tau-rate model cannot show.

Both share the state update ``x_{k+1} = (Phi_tau + Gamma_N K C) x_k + Gamma_N v_k``, so
python-control's ``initial_response``, ``forced_response``, ``poles`` and ``interconnect``
apply directly. :func:`intersample_response` simulates the fine-grid model with
python-control and unlifts it: a ``TimeResponseData`` on ``t = j tau / (N s)``, the grid of
:func:`jbeam.control.simulate.simulate_pof`.

Files: :func:`load_controller` (the one loader of ``controller.json``) reads the certified
gain exactly as written (:class:`PofController`), :func:`load_plant` reads ``plant.npz``
(the design model and its sampled matrices, :class:`PofPlant`); see
:mod:`jbeam.io.controller`. Both carry ``designed_for``
(:func:`jbeam.io.controller.design_description`: the sensor chain, i.e. what ``y`` is, the
disturbance, the design model, the voltage limit, and ``plant``: what the plant model is
built from, :func:`jbeam.io.controller.plant_record`). A controller and a plant that do not
belong together - built for different sensor chains, or for another beam, mesh, patch
layout, damping, number of modes, tau or N - are never paired: :func:`check_pair` (called
by ``load_plant(..., controller=)``, :func:`lifted_closed_loop` and
:func:`intersample_response`) raises one line naming both files and the field. Files written
before the record existed (controller.json version 1 has no ``designed_for``; version 2
files written before ``designed_for["plant"]`` lack that key) load; they are paired on what
every file carries (tau, N, the sizes, the sensor chain and design model where
``designed_for`` exists), with a :class:`PairingNotCheckedWarning` saying what was not
checked.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np

from jbeam.control.discretise import modal_sampled_systems
from jbeam.control.pof_design import PofDesign
from jbeam.design.certify import CertifiedDesign
from jbeam.io.controller import sensor_chain_label
from jbeam.model.statespace import StateSpace

__all__ = ["PofController", "PofPlant", "load_controller", "load_plant", "check_pair",
           "PairingNotCheckedWarning",
           "plant_statespace",
           "lifted_plant", "lifted_closed_loop", "closed_loop_statespace",
           "design_closed_loop", "intersample_response"]

_PLANT_KEYS = ("A", "B", "C", "D", "E", "C_tip", "omega", "zeta", "tau", "N")


def _control():
    try:
        import control
    except ImportError:
        raise ImportError("jbeam.io.interop needs python-control: pip install 'jbeam[interop]' "
                          "(or pip install 'control>=0.10')") from None
    return control


# --------------------------------------------------------------------------- the files


@dataclasses.dataclass(frozen=True)
class PofController:
    """The POF controller of ``controller.json`` (host side, NumPy).

    Attributes:
        K_blocks: (N, m, p) gain blocks [V/V] exactly as in the file; block l acts on
            sub-interval l.
        tau: output-sampling interval [s]; Delta: tau / N [s]; N: sub-intervals.
        G: (n, p) output-injection gain the LMI design matched.
        poles: (n_c,) complex injection poles (discrete, at tau).
        layout: patch layout (centres [m], patch length [m], element numbers where
            patches are elements).
        certificate: the certificate's numbers (``certified``, ``rho_reduced``,
            ``peak_voltage_V``, ``impulse_Ns``, ...).
        gain_kind: ``"lmi"`` or ``"refined"`` - which gain the file holds.
        data: the whole file as read.
        designed_for: :func:`jbeam.io.controller.design_description` of the design (the
            sensor chain behind which K [V/V] acts: ``designed_for["sensor_chain"]["y"]``
            says what y is; ``designed_for["plant"]`` the plant it belongs to, absent in
            files written before it existed); None for a file written before
            ``designed_for`` existed.
        source: the file it was read from ("" if built in memory).
    """

    K_blocks: np.ndarray
    tau: float
    Delta: float
    N: int
    G: np.ndarray
    poles: np.ndarray
    layout: dict
    certificate: dict
    gain_kind: str
    data: dict
    designed_for: dict | None = None
    source: str = ""

    @property
    def m(self) -> int:
        return self.K_blocks.shape[1]

    @property
    def p(self) -> int:
        return self.K_blocks.shape[2]

    @property
    def K(self) -> np.ndarray:
        """(N m, p) the stacked gain ``[K_0; ...; K_{N-1}]`` [V/V] (a view of K_blocks)."""
        return self.K_blocks.reshape(self.N * self.m, self.p)

    @property
    def gain(self):
        """The controller as a static python-control ``StateSpace`` (``dt = tau``): inputs
        ``y[0..p-1]`` (the sensor samples [V]), outputs ``u[0..N m-1]`` (the held
        voltages of the period [V]), ``D = K``."""
        control = _control()
        Nm, p = self.N * self.m, self.p
        return control.ss(np.zeros((0, 0)), np.zeros((0, p)), np.zeros((Nm, 0)), self.K,
                          self.tau, inputs=[f"y[{j}]" for j in range(p)],
                          outputs=[f"u[{i}]" for i in range(Nm)], name="jbeam_pof_gain")


def _read_controller(path: Path) -> dict:
    """The raw controller dict of ``controller.json``, or of ``optimize.json``'s ``"best"``
    (the same format); ValueError if it is neither."""
    data = json.loads(path.read_text())
    if isinstance(data, dict) and "format" not in data and "best" in data:  # optimize.json
        if data["best"] is None:
            raise ValueError(f"{path}: this jbeam optimize run certified no design (its "
                             "'best' is null): there is no controller to load")
        data = data["best"]
    if not isinstance(data, dict) or data.get("format") != "jbeam-pof-controller":
        raise ValueError(f"{path}: not a jbeam controller file (no "
                         f"'format': 'jbeam-pof-controller')")
    return data


def load_controller(path: str | Path) -> PofController:
    """Read ``controller.json`` (written by :func:`jbeam.io.controller.write_controller`),
    or the certified answer (``"best"``, the same format) of ``jbeam optimize``'s
    ``optimize.json``. jbeam's one controller loader.

    Args:
        path: the file.

    Returns:
        :class:`PofController`; ``K_blocks`` holds the file's numbers bit for bit (JSON
        floats are written with Python's round-trip ``repr``); ``designed_for`` the
        file's design description - None for a file written before it existed
        (controller.json version 1): such a file loads, and :func:`check_pair` then
        compares only tau, N and the sizes, with a :class:`PairingNotCheckedWarning`.

    Raises:
        ValueError: not a jbeam controller file, or its gain has the wrong shape.
    """
    path = Path(path)
    data = _read_controller(path)
    missing = [k for k in ("N", "tau_s", "K_blocks_V_per_V") if k not in data]
    if missing:
        raise ValueError(f"{path}: controller file without {', '.join(missing)}")
    N = int(data["N"])
    K_blocks = np.asarray(data["K_blocks_V_per_V"], dtype=float)
    if K_blocks.ndim != 3 or K_blocks.shape[0] != N:
        raise ValueError(f"{path}: K_blocks_V_per_V has shape {K_blocks.shape}; expected "
                         f"(N, m, p) with N = {N}")
    tau = float(data["tau_s"])
    poles = np.array([complex(re, im) for re, im in data.get("poles", [])])
    described = data.get("designed_for")
    return PofController(K_blocks=K_blocks, tau=tau, Delta=float(data.get("Delta_s", tau / N)),
                         N=N, G=np.asarray(data.get("G", []), dtype=float), poles=poles,
                         layout=dict(data.get("layout", {})),
                         certificate=dict(data.get("certificate", {})),
                         gain_kind=str(data.get("gain", "")), data=data,
                         designed_for=dict(described) if described else None,
                         source=str(path))


@dataclasses.dataclass(frozen=True)
class PofPlant:
    """The design model of ``plant.npz`` and its sampled matrices (host side, NumPy).

    Attributes:
        ss: the continuous modal model (:class:`jbeam.model.statespace.StateSpace` of NumPy
            arrays; pass it to :func:`jbeam.control.simulate.simulate_pof` as is).
        tau: output-sampling interval [s]; N: sub-intervals.
        Phi_tau: (n, n) transition over tau; Gamma_N: (n, N m) lifted input matrix - the
            matrices the design was certified with.
        designed_for: :func:`jbeam.io.controller.design_description` of the design the
            file was written for (its sensor chain is the one ``C`` models); None for a
            file written before it existed or a plant built in memory.
        source: the file it was read from ("" if built in memory).
    """

    ss: StateSpace
    tau: float
    N: int
    Phi_tau: np.ndarray
    Gamma_N: np.ndarray
    designed_for: dict | None = None
    source: str = ""

    @property
    def E(self) -> np.ndarray:
        """(n, 1) tip-force input [per N]: ``X0 = E[:, 0] r0`` for a tip impulse r0 [N s]."""
        return np.asarray(self.ss.E)

    @property
    def continuous(self):
        """The continuous plant as python-control ``StateSpace`` (:func:`plant_statespace`)."""
        return plant_statespace(self.ss)

    def tap_state(self, r0: float, duration: float = 0.0) -> np.ndarray:
        """(n,) the state the tap leaves: ``X0`` of python-control's ``initial_response``
        for the tap a design was certified for (``ctrl.certificate["impulse_Ns"]``,
        ``["tap_duration_s"]``).

        Args:
            r0: tip impulse [N s].
            duration: 0 for an ideal impulse (``E r0``), else the length [s] of a half
                sine ``f(t) = (pi r0 / 2T) sin(pi t / T)`` of the same impulse; the state
                is that at its end, ``(nu^2 / 2) (A^2 + nu^2 I)^-1 (I + e^{A T}) E r0``,
                ``nu = pi / T`` (:mod:`jbeam.control.arrival`), from which the loop acts.
        """
        x = np.asarray(self.ss.E, float)[:, 0] * float(r0)
        T = float(duration)
        if not T > 0:
            if T != 0 or not np.isfinite(T):
                raise ValueError(f"duration = {duration!r}: must be a finite number >= 0 [s]")
            return x
        import scipy.linalg as sl

        A = np.asarray(self.ss.A, float)
        nu = np.pi / T
        n = A.shape[0]
        return 0.5 * nu**2 * np.linalg.solve(A @ A + nu**2 * np.eye(n),
                                             (np.eye(n) + sl.expm(A * T)) @ x)

    @classmethod
    def from_statespace(cls, ss: StateSpace, tau: float, N: int) -> PofPlant:
        """A plant from a jbeam modal model, sampled as the design samples it."""
        Phi_tau, Gamma_N = _sampled(ss, float(tau), int(N))
        return cls(ss=_numpy_ss(ss), tau=float(tau), N=int(N), Phi_tau=Phi_tau,
                   Gamma_N=Gamma_N)


def load_plant(path: str | Path, *, controller: PofController | None = None) -> PofPlant:
    """Read ``plant.npz`` (written by :func:`jbeam.io.controller.write_plant`).

    Args:
        path: the file.
        controller: optional :class:`PofController` to be paired with this plant:
            :func:`check_pair` is applied (where either file predates the plant record,
            only tau, N and the sizes are compared, with a warning).

    Returns:
        :class:`PofPlant` (its ``continuous`` is the python-control plant; the lifted
        models are :func:`lifted_plant` and :func:`lifted_closed_loop`); ``designed_for``
        None for a file written before it existed.

    Raises:
        ValueError: a key is missing, the shapes do not fit together, or ``controller``
            does not belong to this plant (another sensor chain, beam, mesh, patch
            layout, damping, n_modes, tau or N: :func:`check_pair`).
    """
    path = Path(path)
    with np.load(path, allow_pickle=False) as f:
        missing = [k for k in _PLANT_KEYS if k not in f.files]
        if missing:
            raise ValueError(f"{path}: not a jbeam plant file (missing {', '.join(missing)})")
        a = {k: np.asarray(f[k]) for k in f.files}
    described = json.loads(str(a.pop("designed_for"))) if "designed_for" in a else None
    tau, N = float(a["tau"]), int(a["N"])
    ss = StateSpace(A=a["A"].astype(float), B=a["B"].astype(float), C=a["C"].astype(float),
                    D=a["D"].astype(float), E=a["E"].astype(float),
                    C_tip=a["C_tip"].astype(float), omega=a["omega"].astype(float),
                    zeta=a["zeta"].astype(float))
    n, m = ss.B.shape
    if "Phi_tau" in a and "Gamma_N" in a:
        Phi_tau, Gamma_N = a["Phi_tau"].astype(float), a["Gamma_N"].astype(float)
    else:
        Phi_tau, Gamma_N = _sampled(ss, tau, N)
    if Phi_tau.shape != (n, n) or Gamma_N.shape != (n, N * m):
        raise ValueError(f"{path}: Phi_tau {Phi_tau.shape} / Gamma_N {Gamma_N.shape} do not "
                         f"fit n = {n}, N m = {N * m}")
    plant = PofPlant(ss=ss, tau=tau, N=N, Phi_tau=Phi_tau, Gamma_N=Gamma_N,
                     designed_for=described, source=str(path))
    if controller is not None:
        check_pair(controller, plant, _stacklevel=3)
    return plant


def _chain_words(chain) -> str | None:
    try:
        return sensor_chain_label(chain)
    except (KeyError, TypeError):
        return None


class PairingNotCheckedWarning(UserWarning):
    """A controller and a plant paired although one of the files predates the plant
    record (``designed_for["plant"]``): only tau, N, the sizes (and, where
    ``designed_for`` exists, the sensor chain and the design model) could be compared."""


def _flat(record: dict, prefix: str = "") -> dict:
    """A nested record as ``{"beam.length_m": 0.2, ...}`` (insertion order kept)."""
    out = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flat(value, name + "."))
        else:
            out[name] = value
    return out


def _same(a, b) -> bool:
    """Equal strings / ints / bools; floats (and lists of them) within 1e-12 relative."""
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return (isinstance(a, (list, tuple)) and isinstance(b, (list, tuple))
                and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b)))
    if isinstance(a, str) or isinstance(b, str) or isinstance(a, bool) or isinstance(b, bool):
        return a == b
    try:
        return bool(np.isclose(float(a), float(b), rtol=1e-12, atol=0))
    except (TypeError, ValueError):
        return a == b


def _value_words(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value_words(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.12g}"
    return str(v)


def _differences(a: dict, b: dict) -> list[tuple[str, object, object]]:
    """``(field, a's value, b's value)`` for every field both records carry and that
    differs (fields only one of them has - a newer record's - are not compared)."""
    fa, fb = _flat(a), _flat(b)
    return [(k, fa[k], fb[k]) for k in fa
            if k != "fingerprint" and k in fb and not _same(fa[k], fb[k])]


def _what_both_carry(controller: PofController, plant: PofPlant) -> list:
    """The fields every file carries, version 1 included: tau, N and the sizes (from the
    loaded arrays), and the design model where both have ``designed_for``."""
    n, m = plant.ss.B.shape
    p = plant.ss.C.shape[0]
    diffs = [(k, a, b) for k, a, b in (
        ("sampling.tau_s", float(controller.tau), float(plant.tau)),
        ("sampling.N", int(controller.N), int(plant.N)),
        ("sizes.actuators (K's columns m)", int(controller.m), int(m)),
        ("sizes.sensors (K's rows p)", int(controller.p), int(p)))
        if not _same(a, b)]
    G = np.asarray(controller.G)
    if G.ndim == 2 and G.size and G.shape[0] != n:
        diffs.append(("sizes.states (G's rows, 2 n_modes)", int(G.shape[0]), int(n)))
    da = (controller.designed_for or {}).get("design_model")
    db = (plant.designed_for or {}).get("design_model")
    if da and db:
        diffs += [(f"design_model.{k}", da[k], db[k]) for k in ("n_modes", "n_elements")
                  if k in da and k in db and not _same(da[k], db[k])]
    return diffs


def check_pair(controller: PofController, plant: PofPlant, *, _stacklevel: int = 2) -> None:
    """Refuse to pair a controller and a plant that do not belong together.

    A controller belongs to the plant it was designed on. Three checks, in order:

    1. The sensor chain. K [V/V] multiplies the sensor voltage y of the chain it was
       designed behind (``designed_for["sensor_chain"]``: amplifier kind and gain); the
       plant's ``C`` models one chain. Two chains differ when their amplifier kind
       differs or their gain differs by more than 1e-12 relative.
    2. The plant record (``designed_for["plant"]``, :func:`jbeam.io.controller.plant_record`:
       the beam and its materials, the mesh, the patch centres and length, the damping,
       the design model's modes, the sensor chain, tau and N). Every field both files
       record is compared (floats within 1e-12 relative); one that differs is refused.
    3. Where either file predates the record (controller.json version 1, which has no
       ``designed_for``, or version 2 written before ``designed_for["plant"]``): what
       every file carries - tau, N, the numbers of actuators, sensors and states, and the
       design model's ``n_modes`` / ``n_elements`` where both have ``designed_for`` - is
       compared, and a :class:`PairingNotCheckedWarning` names the file and says that the
       beam and the patches could not be checked (they are not refused: nothing says they
       differ). A plant built in memory (:meth:`PofPlant.from_statespace`, no source
       file) is yours to pair: the same comparison, no warning.

    Raises:
        ValueError: one line naming both files and what differs, e.g. "controller.json
            was designed for a charge amplifier (Gq = 1e9 V/C) but plant.npz models a
            current amplifier (Gc = 100 V s/C): ...", or "a/controller.json and
            b/plant.npz are not from the same plant: patches.actuator_centres_m is
            [0.0375, 0.0875] in a/controller.json but [0.0327, 0.0644] in b/plant.npz;
            ...".
    """
    a = (controller.designed_for or {}).get("sensor_chain")
    b = (plant.designed_for or {}).get("sensor_chain")
    if a and b:
        ga, gb = (c.get("gain") or {} for c in (a, b))
        same = (a.get("amplifier") == b.get("amplifier")
                and ga.get("units") == gb.get("units")
                and np.isclose(float(ga.get("value", np.nan)), float(gb.get("value", np.nan)),
                               rtol=1e-12, atol=0))
        if not same:
            c_name = Path(controller.source).name or "the controller"
            p_name = Path(plant.source).name or "the plant"
            raise ValueError(f"{c_name} was designed for a {_chain_words(a) or a} but "
                             f"{p_name} models a {_chain_words(b) or b}: K [V/V] acts on the "
                             "y of its own sensor chain; pair files from the same design")
    c_name = controller.source or "the controller"
    p_name = plant.source or "the plant"
    ra = (controller.designed_for or {}).get("plant")
    rb = (plant.designed_for or {}).get("plant")
    recorded = bool(ra) and bool(rb)
    diffs = _differences(ra, rb) if recorded else []
    diffs += [d for d in _what_both_carry(controller, plant)
              if not any(d[0] == e[0] for e in diffs)]
    if diffs:
        field, va, vb = diffs[0]
        rest = [d[0] for d in diffs[1:]]
        if len(rest) > 4:
            rest = rest[:4] + [f"{len(rest) - 4} more"]
        also = f" (also different: {', '.join(rest)})" if rest else ""
        raise ValueError(f"{c_name} and {p_name} are not from the same plant: {field} is "
                         f"{_value_words(va)} in {c_name} but {_value_words(vb)} in "
                         f"{p_name}{also}; K belongs to the plant it was designed on - "
                         "pair files from the same design")
    if recorded:
        return
    old = [name for name, obj, rec in ((c_name, controller, ra), (p_name, plant, rb))
           if not rec and obj.source]
    if old:
        warnings.warn(f"{' and '.join(old)} {'predates' if len(old) == 1 else 'predate'} "
                      "jbeam's plant record (designed_for.plant): "
                      f"{Path(c_name).name} and {Path(p_name).name} were paired on tau, N "
                      "and the sizes only, not on the beam, the patches or the damping; "
                      "write both again with jbeam design --out to have them checked",
                      PairingNotCheckedWarning, stacklevel=_stacklevel)


# --------------------------------------------------------------------------- sampling


def _numpy_ss(ss: StateSpace) -> StateSpace:
    return StateSpace(**{f.name: np.asarray(getattr(ss, f.name), dtype=float)
                         for f in dataclasses.fields(ss)})


def _is_modal(ss: StateSpace) -> bool:
    """``A = [[0, I], [-diag(omega^2), -diag(2 zeta omega)]]``, ``B = [0; B_modal]``."""
    A, B = np.asarray(ss.A, float), np.asarray(ss.B, float)
    om, ze = np.asarray(ss.omega, float), np.asarray(ss.zeta, float)
    r = om.shape[0]
    if A.shape != (2 * r, 2 * r):
        return False
    ref = np.block([[np.zeros((r, r)), np.eye(r)],
                    [-np.diag(om**2), -np.diag(2 * ze * om)]])
    return (np.allclose(A, ref, rtol=1e-12, atol=0) and not np.any(B[:r])
            and not np.any(np.asarray(ss.E, float)[:r]))


def _zoh(ss: StateSpace, h: float):
    """``(Phi, Gamma)`` over h [s] (host NumPy): the per-mode closed form of SPEC §15 for a
    modal model (what the design certifies with), else ``scipy.linalg.expm``."""
    A, B = np.asarray(ss.A, float), np.asarray(ss.B, float)
    if _is_modal(ss):

        r = ss.omega.shape[0]
        sy = modal_sampled_systems(np.asarray(ss.omega, float), np.asarray(ss.zeta, float),
                                   B[r:], h, 1)
        return np.asarray(sy.Phi), np.asarray(sy.Gamma)
    import scipy.linalg as sl

    n, m = B.shape
    F = sl.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * h)
    return F[:n, :n], F[:n, n:]


def _sampled(ss: StateSpace, tau: float, N: int):
    """``(Phi_tau, Gamma_N)`` as the design computes them."""
    Phi_tau, _ = _zoh(ss, tau)
    Phi, Gamma = _zoh(ss, tau / N)
    blocks = [Gamma]
    for _ in range(N - 1):
        blocks.append(Phi @ blocks[-1])
    return Phi_tau, np.concatenate(blocks[::-1], axis=1)


def _gain(gain, N: int, m: int, p: int, tau: float) -> np.ndarray:
    """The (N m, p) gain of a PofController, a CertifiedDesign (its proposed gain) or an
    array; never silently the LMI gain of a bare PofDesign."""

    if isinstance(gain, PofController):
        if gain.N != N or not np.isclose(gain.tau, tau, rtol=1e-12, atol=0):
            raise ValueError(f"the controller is for tau = {gain.tau:g} s, N = {gain.N}; the "
                             f"plant is sampled at tau = {tau:g} s, N = {N}")
        K = gain.K
    elif isinstance(gain, CertifiedDesign):
        if gain.K is None:
            raise ValueError(f"the certified design has no gain: {'; '.join(gain.reasons)}")
        K = gain.K
    elif isinstance(gain, PofDesign):
        raise TypeError("a PofDesign carries only the LMI gain: pass the CertifiedDesign "
                        "(its proposed, certified gain) or the gain array itself "
                        "(design.K for the LMI gain on purpose)")
    else:
        K = gain
    K = np.asarray(K, dtype=float)
    if K.shape != (N * m, p):
        raise ValueError(f"K has shape {K.shape}; expected (N m, p) = ({N * m}, {p})")
    return K


def _intersample_maps(ss: StateSpace, K, tau: float, N: int, substeps: int):
    """Fine-grid maps of one period: ``x(k tau + i h) = X[i] x_k + F[i] v_k``,
    ``h = tau / (N substeps)``, ``i = 0 .. N substeps`` (X: (S+1, n, n), F: (S+1, n, N m))."""
    C = np.asarray(ss.C, float)
    n, m = np.asarray(ss.B).shape
    Phi_h, Gamma_h = _zoh(ss, tau / (N * substeps))
    K_l = K.reshape(N, m, C.shape[0])
    S = N * substeps
    X, F = np.zeros((S + 1, n, n)), np.zeros((S + 1, n, N * m))
    X[0] = np.eye(n)
    for i in range(S):
        l = i // substeps
        X[i + 1] = Phi_h @ X[i] + Gamma_h @ K_l[l] @ C
        F[i + 1] = Phi_h @ F[i]
        F[i + 1][:, l * m:(l + 1) * m] += Gamma_h
    return X, F


# --------------------------------------------------------------------------- the models


def _state_names(ss: StateSpace):
    r = np.asarray(ss.A).shape[0] // 2
    return [f"g{i + 1}" for i in range(r)] + [f"gdot{i + 1}" for i in range(r)]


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
    m, p = np.asarray(ss.B).shape[1], np.asarray(ss.C).shape[0]
    A = np.asarray(ss.A, float)
    B = np.hstack([np.asarray(ss.B, float), np.asarray(ss.E, float)])
    C = np.vstack([np.asarray(ss.C, float), np.asarray(ss.C_tip, float)])
    D = np.zeros((p + 1, m + 1))
    D[:p, :m] = np.asarray(ss.D, float)
    return control.ss(A, B, C, D, states=_state_names(ss),
                      outputs=[f"y{i + 1}" for i in range(p)] + ["w_tip"],
                      inputs=[f"u{j + 1}" for j in range(m)] + ["f_tip"], name="jbeam_plant")


def _lifted(ss: StateSpace, K, tau: float, N: int, substeps: int | None, Phi_tau, Gamma_N,
            *, closed: bool, name: str):
    control = _control()
    C = np.asarray(ss.C, float)
    C_tip = np.asarray(ss.C_tip, float)
    p, m = C.shape[0], np.asarray(ss.B).shape[1]
    if np.any(np.asarray(ss.D)):
        raise ValueError("the plant has a direct feedthrough D != 0: the sampled loop "
                         "u = K y(k tau) would be algebraic; jbeam's plants have D = 0")
    if substeps is not None and (int(substeps) != substeps or substeps < 1):
        raise ValueError(f"substeps = {substeps!r}: must be None (tau-rate) or an int >= 1")
    Nm = N * m
    if Phi_tau is None:
        Phi_tau, Gamma_N = _sampled(ss, tau, N)
    A = Phi_tau + Gamma_N @ K @ C
    outputs, Cs, Ds = [f"y[{j}]" for j in range(p)], [C], [np.zeros((p, Nm))]
    if closed:
        outputs += [f"u[{i}]" for i in range(Nm)]
        Cs.append(K @ C)
        Ds.append(np.eye(Nm))
    if substeps is None:
        outputs.append("w_tip")
        Cs.append(C_tip)
        Ds.append(np.zeros((1, Nm)))
    else:
        X, F = _intersample_maps(ss, K, tau, N, int(substeps))
        S = N * int(substeps)
        outputs += [f"w_tip[{i}]" for i in range(S)]
        Cs.append(np.einsum("n,inj->ij", C_tip[0], X[:S]))
        Ds.append(np.einsum("n,inj->ij", C_tip[0], F[:S]))
    inputs = [f"{'v' if closed else 'u'}[{i}]" for i in range(Nm)]
    return control.ss(A, Gamma_N, np.vstack(Cs), np.vstack(Ds), float(tau),
                      states=_state_names(ss), inputs=inputs, outputs=outputs, name=name)


def closed_loop_statespace(ss: StateSpace, K, tau: float, N: int, *,
                           substeps: int | None = None):
    """The POF loop lifted to tau, as a discrete python-control ``StateSpace``.

    Args:
        ss: modal state space of the plant the loop is closed around (reduced or full order).
        K: (N m, p) POF gain [V/V] (an array, a :class:`PofController` or a
            ``CertifiedDesign``), block l applied on sub-interval l.
        tau: output-sampling interval [s] (the system's ``dt``); N: sub-intervals.
        substeps: None for the tau-rate model (tip at ``t = k tau`` only), or s >= 1 for
            the fine-grid model (tip at ``t = k tau + i Delta / s``, ``i < N s``).

    Returns:
        ``control.StateSpace`` with ``dt = tau``, ``A = Phi_tau + Gamma_N K C``,
        ``B = Gamma_N``; inputs ``v[l m + j]`` [V]; outputs ``y[j]`` [V] (at k tau),
        ``u[l m + j]`` [V] (held voltages), then ``w_tip`` or ``w_tip[i]`` [m] (see the
        module docstring). An impulse r0 [N s] is ``X0 = E r0``.
    """
    m, p = np.asarray(ss.B).shape[1], np.asarray(ss.C).shape[0]
    K = _gain(K, N, m, p, tau)
    return _lifted(ss, K, float(tau), int(N), substeps, None, None, closed=True,
                   name="jbeam_pof_loop")


def lifted_closed_loop(plant: PofPlant, gain, *, substeps: int | None = None):
    """The POF loop of a loaded plant and gain (:func:`closed_loop_statespace`, built on
    the file's ``Phi_tau`` and ``Gamma_N``, so its poles are the certified loop's).

    Args:
        plant: :class:`PofPlant`; gain: :class:`PofController` (tau and N must match the
            plant), ``CertifiedDesign`` or (N m, p) array [V/V]; substeps: as
            :func:`closed_loop_statespace`.

    Raises:
        ValueError: a PofController designed for another plant (another sensor chain,
            beam, patch layout, n_modes, ...: :func:`check_pair`), or for another tau / N.
    """
    m, p = plant.ss.B.shape[1], plant.ss.C.shape[0]
    K = _gain(gain, plant.N, m, p, plant.tau)
    if isinstance(gain, PofController):
        check_pair(gain, plant, _stacklevel=3)
    return _lifted(plant.ss, K, plant.tau, plant.N, substeps, plant.Phi_tau, plant.Gamma_N,
                   closed=True, name="jbeam_pof_loop")


def lifted_plant(plant: PofPlant, *, substeps: int | None = None):
    """The open-loop plant lifted to tau: inputs ``u[l m + j]`` [V] (the voltage held on
    sub-interval l), outputs ``y[j]`` [V] at k tau and ``w_tip`` / ``w_tip[i]`` [m] (as
    :func:`closed_loop_statespace`), ``A = Phi_tau``, ``B = Gamma_N``. Closing it with
    :attr:`PofController.gain` (``control.interconnect``, u = K y + v) gives
    :func:`lifted_closed_loop`."""
    m, p = plant.ss.B.shape[1], plant.ss.C.shape[0]
    K = np.zeros((plant.N * m, p))
    return _lifted(plant.ss, K, plant.tau, plant.N, substeps, plant.Phi_tau, plant.Gamma_N,
                   closed=False, name="jbeam_lifted_plant")


def design_closed_loop(design, gain=None, *, substeps: int | None = None):
    """:func:`closed_loop_statespace` of a design, with an explicit gain.

    Args:
        design: a ``CertifiedDesign`` (its gain defaults to the proposed one, ``cd.K``,
            the gain ``controller.json`` holds) or a ``PofDesign`` (then ``gain`` is
            required: a PofDesign carries only the LMI gain, which is not what was
            certified when the gain was refined).
        gain: optional (N m, p) gain [V/V] or :class:`PofController`.
        substeps: as :func:`closed_loop_statespace`.

    Raises:
        TypeError: a PofDesign without ``gain``.
    """

    if isinstance(design, CertifiedDesign):
        if design.design is None:
            raise ValueError(f"the design step failed: {'; '.join(design.reasons)}")
        d = design.design
        gain = design if gain is None else gain
    else:
        d = design
        if gain is None:
            raise TypeError("design_closed_loop(PofDesign) needs gain=: a PofDesign carries "
                            "only the LMI gain; pass the CertifiedDesign for its proposed "
                            "(certified) gain, or gain=design.K for the LMI gain on purpose")
    return closed_loop_statespace(d.ss, gain, d.tau, d.N, substeps=substeps)


# --------------------------------------------------------------------------- simulation


def intersample_response(plant: PofPlant, gain=None, *, n_periods: int, r0=None, X0=None,
                         V=None, substeps: int = 4):
    """The POF loop's response on the fine grid, simulated by python-control.

    Runs ``control.forced_response`` of :func:`lifted_closed_loop` (fine-grid model) over
    ``n_periods`` periods and unlifts it onto ``t = j tau / (N s)``,
    ``j = 0 .. n_periods N s - 1`` (the grid of :func:`jbeam.control.simulate.simulate_pof`).

    Args:
        plant: :class:`PofPlant`.
        gain: :class:`PofController`, ``CertifiedDesign`` or (N m, p) array [V/V];
            None for the open loop.
        n_periods: tau periods simulated.
        r0: tip impulse [N s] (``X0 = E r0``); or X0: (n,) initial state. Neither: zero.
        V: optional (N m, n_periods) lifted extra voltage [V] (column k: period k).
        substeps: grid points per sub-interval Delta (s >= 1).

    Returns:
        ``control.TimeResponseData``: ``time`` (T,) [s]; ``outputs`` ``y[j]`` (the sensor
        voltages, continuous in time) [V], ``u[j]`` (the held actuator voltages) [V],
        ``w_tip`` [m], each (T,); ``states`` (n, T); ``inputs`` ``v[j]`` (the held extra
        voltage) [V]. Tip peak between samples: ``abs(resp.outputs[-1]).max()``.
    """
    control = _control()
    ss, N, tau = plant.ss, plant.N, plant.tau
    n, m = ss.B.shape
    p = ss.C.shape[0]
    s = int(substeps)
    K = np.zeros((N * m, p)) if gain is None else _gain(gain, N, m, p, tau)
    if isinstance(gain, PofController):
        check_pair(gain, plant, _stacklevel=3)
    sys = lifted_closed_loop(plant, K, substeps=s)
    if X0 is None:
        X0 = np.zeros(n) if r0 is None else np.asarray(ss.E, float)[:, 0] * float(r0)
    elif r0 is not None:
        raise ValueError("give r0 or X0, not both")
    V = np.zeros((N * m, n_periods)) if V is None else np.asarray(V, dtype=float)
    if V.shape != (N * m, n_periods):
        raise ValueError(f"V has shape {V.shape}; expected (N m, n_periods) = "
                         f"({N * m}, {n_periods})")
    resp = control.forced_response(sys, T=np.arange(n_periods) * tau, U=V, X0=X0,
                                   return_x=True)
    xk = resp.states                                               # (n, n_periods)
    X, F = _intersample_maps(ss, K, tau, N, s)
    S = N * s
    x_fine = (np.einsum("inj,jk->kin", X[:S], xk)
              + np.einsum("inj,jk->kin", F[:S], V)).reshape(-1, n).T          # (n, T)
    u_held = resp.outputs[p:p + N * m].T.reshape(n_periods, N, m)
    u_fine = np.repeat(u_held, s, axis=1).reshape(-1, m).T                     # (m, T)
    v_fine = np.repeat(V.T.reshape(n_periods, N, m), s, axis=1).reshape(-1, m).T
    w_fine = resp.outputs[p + N * m:].T.reshape(-1)                            # (T,)
    y_fine = np.asarray(ss.C, float) @ x_fine
    t = np.arange(n_periods * S) * (tau / S)
    return control.TimeResponseData(
        t, np.vstack([y_fine, u_fine, w_fine[None]]), x_fine, v_fine,
        output_labels=[f"y[{j}]" for j in range(p)] + [f"u[{j}]" for j in range(m)]
        + ["w_tip"], state_labels=_state_names(ss),
        input_labels=[f"v[{j}]" for j in range(m)], sysname="jbeam_pof_loop_fine",
        title=f"POF loop, fine grid tau / {S}")
