"""python-control interop: the files loaded into python-control, simulated by it (SPEC §8, §14).

References: python-control's own simulation (``initial_response`` / ``forced_response``),
sampling (``c2d``) and interconnection (``interconnect``, ``feedback``) - independent
implementations of discrete simulation, ZOH sampling and loop algebra - against
jbeam.control.simulate.simulate_pof (the JAX multirate simulator) for the same gain, at the
sampling instants and on the fine grid between them.

One design for the module: the paper's configuration through ``certify`` (reduced model
only). Where a test must tell the proposed gain from the LMI gain it gives the design a
proposed gain that differs (as a refinement does).
"""

import dataclasses
import json
import re
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

control = pytest.importorskip("control")

from jbeam.control.simulate import response_metrics, simulate_pof  # noqa: E402
from jbeam.io.controller import write_controller, write_plant  # noqa: E402
from jbeam.io.interop import (  # noqa: E402
    PofPlant,
    closed_loop_statespace,
    design_closed_loop,
    intersample_response,
    lifted_closed_loop,
    lifted_plant,
    load_controller,
    load_plant,
)

S = 4            # substeps per sub-interval, as the reports use
N_PERIODS = 60   # 0.24 s at tau = 4 ms


@pytest.fixture(scope="module")
def cd(paper_certified):
    """The session's certify(paper_config(), full_order=False) (tests/conftest.py)."""
    return paper_certified


@pytest.fixture(scope="module")
def files(cd, tmp_path_factory):
    out = tmp_path_factory.mktemp("interop")
    return write_controller(cd, out / "controller.json"), write_plant(cd, out / "plant.npz")


@pytest.fixture(scope="module")
def ctrl(files):
    return load_controller(files[0])


@pytest.fixture(scope="module")
def plant(files):
    return load_plant(files[1])


@pytest.fixture(scope="module")
def r0(cd):
    return float(cd.config.disturbance_impulse)


@pytest.fixture(scope="module")
def jbeam_fine(plant, ctrl, r0):
    """simulate_pof of the loaded plant and gain on the fine grid."""
    return simulate_pof(plant.ss, jnp.asarray(ctrl.K), plant.tau, N=plant.N,
                        n_periods=N_PERIODS, substeps=S, r0=r0)


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


def test_controller_round_trip_is_bit_for_bit(cd, ctrl):
    """write_controller -> load_controller gives cd.K bit for bit, as N blocks of m x p."""
    N, m, p = cd.design.N, cd.design.ss.B.shape[1], cd.design.ss.C.shape[0]
    assert ctrl.K.dtype == np.float64 and ctrl.K_blocks.shape == (N, m, p)
    assert ctrl.K.tobytes() == np.ascontiguousarray(cd.K, dtype=np.float64).tobytes()
    for l in range(N):
        assert np.array_equal(ctrl.K_blocks[l], cd.K[l * m:(l + 1) * m])
    assert ctrl.tau == cd.design.tau and ctrl.N == N and ctrl.gain_kind == cd.gain
    assert ctrl.Delta == pytest.approx(cd.design.tau / N, rel=1e-15)
    gain = ctrl.gain
    assert control.isdtime(gain, strict=True) and gain.dt == ctrl.tau and gain.nstates == 0
    assert gain.D.tobytes() == ctrl.K.tobytes()


def test_plant_round_trip_and_certified_poles(cd, ctrl, plant):
    """plant.npz holds the design model; the lifted loop's poles are the certified loop's
    (spectral radius equals the certificate's rho to round-off)."""
    for name in ("A", "B", "C", "E", "C_tip", "omega", "zeta"):
        assert np.array_equal(getattr(plant.ss, name), np.asarray(getattr(cd.design.ss, name)))
    assert np.array_equal(plant.Phi_tau, np.asarray(cd.design.systems.Phi_tau))
    assert control.isctime(plant.continuous, strict=True)
    assert plant.continuous.ninputs == 3 and plant.continuous.noutputs == 3
    again = PofPlant.from_statespace(plant.ss, plant.tau, plant.N)   # sampled as designed
    assert rel_err(again.Phi_tau, plant.Phi_tau) < 1e-12
    assert rel_err(again.Gamma_N, plant.Gamma_N) < 1e-12
    loop = lifted_closed_loop(plant, ctrl)
    assert control.isdtime(loop, strict=True) and loop.dt == plant.tau
    rho = np.abs(loop.poles()).max()
    assert rho == pytest.approx(ctrl.certificate["rho_reduced"], rel=1e-10)
    assert rho == pytest.approx(cd.certificate.rho, rel=1e-10)


def test_design_closed_loop_uses_the_proposed_gain(cd, tmp_path):
    """design_closed_loop(cd) is the loop of cd.K (the proposed gain, the one
    controller.json holds), never silently the LMI gain; a bare PofDesign needs the gain
    spelled out."""
    d = cd.design
    Phi_tau, Gamma_N, C = (np.asarray(a) for a in (d.systems.Phi_tau, d.systems.Gamma_N,
                                                   d.ss.C))
    loop = design_closed_loop(cd)
    assert rel_err(loop.A, Phi_tau + Gamma_N @ cd.K @ C) < 1e-10
    assert np.abs(loop.poles()).max() == pytest.approx(cd.certificate.rho, rel=1e-10)
    # a proposed gain that is not the LMI one (as after refinement) is the one followed
    proposed = dataclasses.replace(cd, K=0.8 * np.asarray(d.K), gain="refined")
    refined = design_closed_loop(proposed)
    assert rel_err(refined.A, Phi_tau + Gamma_N @ proposed.K @ C) < 1e-10
    feedback_lmi = Gamma_N @ np.asarray(d.K) @ C
    assert np.abs(refined.A - Phi_tau - feedback_lmi).max() > 0.1 * np.abs(feedback_lmi).max()
    written = load_controller(write_controller(proposed, tmp_path / "controller.json"))
    assert written.K.tobytes() == proposed.K.tobytes() and written.gain_kind == "refined"
    with pytest.raises(TypeError, match="only the LMI gain"):
        design_closed_loop(d)
    lmi = design_closed_loop(d, gain=d.K)                 # the LMI gain, on purpose
    assert np.abs(lmi.poles()).max() == pytest.approx(d.lmi.rho_K, rel=1e-10)
    assert rel_err(design_closed_loop(d, gain=written).A, refined.A) < 1e-14
    assert rel_err(closed_loop_statespace(d.ss, proposed, d.tau, d.N).A, refined.A) < 1e-14


def test_tau_rate_loop_matches_jbeam_simulation(plant, ctrl, r0, jbeam_fine):
    """control.initial_response of the tau-rate loop equals simulate_pof's y, held u and
    w_tip at t = k tau."""
    loop = lifted_closed_loop(plant, ctrl)
    N, m, p = plant.N, ctrl.m, ctrl.p
    assert loop.output_labels == ([f"y[{j}]" for j in range(p)]
                                  + [f"u[{i}]" for i in range(N * m)] + ["w_tip"])
    resp = control.initial_response(loop, T=np.arange(N_PERIODS) * plant.tau,
                                    X0=plant.E[:, 0] * r0)
    samples = slice(None, None, N * S)
    y, u, w = resp.outputs[:p], resp.outputs[p:p + N * m], resp.outputs[-1]
    assert rel_err(y.T, jbeam_fine.y[samples]) < 1e-9
    assert rel_err(w, jbeam_fine.w_tip[samples]) < 1e-9
    u_jb = np.asarray(jbeam_fine.u).reshape(N_PERIODS, N, S, m)[:, :, 0]    # (k, l, j)
    assert rel_err(u.T.reshape(N_PERIODS, N, m), u_jb) < 1e-9


def test_intersample_response_matches_jbeam_simulation(plant, ctrl, r0, jbeam_fine):
    """intersample_response (python-control's forced_response of the fine-grid lifted
    model, unlifted) equals simulate_pof on its whole grid, including the tip peak
    between samples, which the tau-rate model misses."""
    resp = intersample_response(plant, ctrl, n_periods=N_PERIODS, r0=r0, substeps=S)
    p, m = ctrl.p, ctrl.m
    assert resp.time.shape == jbeam_fine.t.shape
    np.testing.assert_allclose(resp.time, jbeam_fine.t, rtol=1e-13, atol=1e-16)
    assert rel_err(resp.outputs[-1], jbeam_fine.w_tip) < 1e-9
    assert rel_err(resp.outputs[:p].T, jbeam_fine.y) < 1e-9
    assert rel_err(resp.outputs[p:p + m].T, jbeam_fine.u) < 1e-9
    assert rel_err(resp.states.T, jbeam_fine.x) < 1e-9
    peak = np.abs(resp.outputs[-1]).max()
    peak_jb = float(response_metrics(jbeam_fine)["peak_tip"])
    assert peak == pytest.approx(peak_jb, rel=1e-9)
    at_samples = np.abs(resp.outputs[-1][::plant.N * S]).max()
    assert peak > at_samples


def test_intersample_peak_of_the_lmi_gain(plant, cd, r0):
    """The LMI gain on the paper's beam: the tau-rate closed loop sees the tip only at
    the samples (peak 4.1 um for the 1e-4 N s tap, measured), the fine-grid model the
    swing between them (20.8 um); both agree with simulate_pof."""
    K = cd.design.K
    resp = intersample_response(plant, K, n_periods=N_PERIODS, r0=r0, substeps=S)
    tau_rate = control.initial_response(lifted_closed_loop(plant, K),
                                        T=np.arange(N_PERIODS) * plant.tau,
                                        X0=plant.E[:, 0] * r0)
    traj = simulate_pof(plant.ss, jnp.asarray(K), plant.tau, N=plant.N,
                        n_periods=N_PERIODS, substeps=S, r0=r0)
    at_samples = np.abs(tau_rate.outputs[-1]).max()
    between = np.abs(resp.outputs[-1]).max()
    assert at_samples == pytest.approx(np.abs(traj.w_tip[::plant.N * S]).max(), rel=1e-9)
    assert between == pytest.approx(float(jnp.max(jnp.abs(traj.w_tip))), rel=1e-9)
    assert between > 3 * at_samples


def test_open_loop_lifted_plant_matches_c2d(plant, r0):
    """lifted_plant's fine-grid tip outputs equal python-control's c2d(plant, h, 'zoh')
    simulated at h = Delta / s (K = 0: the open loop)."""
    s, n_periods = 2, 10
    h = plant.tau / (plant.N * s)
    P = lifted_plant(plant, substeps=s)
    assert P.ninputs == plant.N * plant.ss.B.shape[1] and P.input_labels[0] == "u[0]"
    X0 = plant.E[:, 0] * r0
    lifted = control.initial_response(P, T=np.arange(n_periods) * plant.tau, X0=X0)
    fine = control.initial_response(control.c2d(plant.continuous, h, "zoh"),
                                    T=np.arange(n_periods * plant.N * s) * h, X0=X0)
    p = plant.ss.C.shape[0]
    w_lifted = lifted.outputs[p:].T.reshape(-1)
    assert rel_err(w_lifted, fine.outputs[-1]) < 1e-9
    assert rel_err(lifted.outputs[:p], fine.outputs[:p, ::plant.N * s]) < 1e-9


def test_interconnect_with_the_gain_is_the_closed_loop(plant, ctrl, r0):
    """control.interconnect of lifted_plant and PofController.gain (connected by signal
    name: y[j] -> gain -> u[i]) and control.feedback both give lifted_closed_loop."""
    s, n_periods = 2, 20
    P = lifted_plant(plant, substeps=s)
    loop = lifted_closed_loop(plant, ctrl, substeps=s)
    p, Nm = ctrl.p, ctrl.N * ctrl.m
    wires = control.interconnect([P, ctrl.gain], inplist=[],
                                 outlist=[f"y[{j}]" for j in range(p)]
                                 + [f"w_tip[{i}]" for i in range(plant.N * s)])
    T, X0 = np.arange(n_periods) * plant.tau, plant.E[:, 0] * r0
    ref = control.initial_response(wires, T=T, X0=X0).outputs
    ours = control.initial_response(loop, T=T, X0=X0).outputs
    keep = np.r_[0:p, p + Nm:ours.shape[0]]                     # y and w_tip rows
    assert rel_err(ours[keep], ref) < 1e-9
    K_ext = np.hstack([ctrl.K, np.zeros((Nm, P.noutputs - p))])   # u = K y, tip not fed back
    fb = control.feedback(P, control.ss([], [], [], K_ext, plant.tau), sign=1)
    assert rel_err(loop.A, fb.A) < 1e-12
    assert rel_err(loop.C[keep], fb.C) < 1e-12 and rel_err(loop.D[keep], fb.D) < 1e-12


def test_extra_voltage_against_a_python_control_loop(plant, ctrl):
    """intersample_response with a lifted extra voltage V (zero state) equals the loop
    closed by hand around c2d(plant, h): each period, u_l = K_l y(k tau) + v_l held, the
    plant stepped by control.forced_response on the fine grid."""
    s, n_periods = 2, 6
    N, m = plant.N, ctrl.m
    h = plant.tau / (N * s)
    rng = np.random.default_rng(3)
    V = np.zeros((N * m, n_periods))
    V[:, 0] = rng.normal(size=N * m) * 50.0                     # a 50 V burst in period 0
    resp = intersample_response(plant, ctrl, n_periods=n_periods, V=V, substeps=s)
    Pd = control.c2d(plant.continuous, h, "zoh")
    x, tips = np.zeros(plant.ss.A.shape[0]), []
    for k in range(n_periods):
        y_k = plant.ss.C @ x
        u = (ctrl.K @ y_k + V[:, k]).reshape(N, m)
        U = np.vstack([np.repeat(u, s, axis=0).T, np.zeros((1, N * s))])   # f_tip = 0
        r = control.forced_response(Pd, T=np.arange(N * s + 1) * h,
                                    U=np.hstack([U, U[:, -1:]]), X0=x, return_x=True)
        tips.append(r.outputs[-1, :-1])
        x = r.states[:, -1]
    assert rel_err(resp.outputs[-1], np.concatenate(tips)) < 1e-9
    assert np.array_equal(resp.inputs[:, :N * s].T.reshape(N, s, m)[:, 0],
                          V[:, 0].reshape(N, m))


def test_substeps_one_is_the_delta_grid(plant, ctrl, r0):
    """intersample_response with substeps=1 lies on the Delta grid (time[1] = Delta) and
    equals every S-th point of the S-substep response (python-control both times)."""
    coarse = intersample_response(plant, ctrl, n_periods=8, r0=r0, substeps=1)
    fine = intersample_response(plant, ctrl, n_periods=8, r0=r0, substeps=S)
    assert coarse.time[1] == pytest.approx(ctrl.Delta, rel=1e-14)
    assert rel_err(coarse.outputs, fine.outputs[:, ::S]) < 1e-10


def test_bad_files_and_mismatches_are_clear_errors(plant, ctrl, files, tmp_path):
    """A controller sampled at another N, a gain of the wrong shape, substeps=0, a file
    that is not a controller and a plant file missing arrays are each a ValueError
    that says so."""
    other = dataclasses.replace(ctrl, N=ctrl.N // 2,
                                K_blocks=ctrl.K_blocks[: ctrl.N // 2].copy())
    with pytest.raises(ValueError, match="plant is sampled at"):
        lifted_closed_loop(plant, other)
    with pytest.raises(ValueError, match=r"expected \(N m, p\)"):
        lifted_closed_loop(plant, ctrl.K[:4])
    with pytest.raises(ValueError, match="substeps"):
        lifted_closed_loop(plant, ctrl, substeps=0)
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="not a jbeam controller file"):
        load_controller(bad)
    np.savez(tmp_path / "p.npz", A=plant.ss.A)
    with pytest.raises(ValueError, match="missing"):
        load_plant(tmp_path / "p.npz")


# --- the README's example and the tap a certificate names ----------------------------------

README = Path(__file__).resolve().parents[1] / "README.md"


def _law_and_rho_as_printed(ns: dict, lines: list, ctrl) -> None:
    """The README example's namespace and printed lines: the law wired from the file
    alone is the loop's (u of period k = K_blocks @ y(k tau), against the lifted loop's
    own outputs), and its printed rho from the poles equals the certificate's."""
    p, Nm = ctrl.p, ctrl.N * ctrl.m
    out = ns["samples"].outputs
    for k in (0, 1, 7):
        np.testing.assert_allclose(ns["held_voltages"](out[:p, k]).reshape(-1),
                                   out[p:p + Nm, k], rtol=1e-12,
                                   atol=1e-12 * np.abs(out[p:p + Nm]).max())
    rho_poles, rho_cert = map(float, lines[1].split())
    assert rho_cert == ctrl.certificate["rho_reduced"]
    assert rho_poles == pytest.approx(rho_cert, rel=1e-9)


def _readme_example() -> str:
    text = README.read_text()
    section = text[text.index("## Interop with python-control"):]
    section = section[:section.index("\n## ", 3)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 1, "the interop section should hold one python example"
    return blocks[0]


def test_readme_interop_example_runs_as_written(files, ctrl, plant, monkeypatch, tmp_path,
                                                capsys):
    """The README's example, verbatim, on the paper's design (the README says "any
    --config"; the default beam it prints numbers for is the slow test below), written
    by write_controller / write_plant in the layout of `jbeam design --out
    results/design`: it runs, it prints the file's sensor chain, its K wired by hand from
    the file (held_voltages) gives python-control's held voltages, its loop's spectral
    radius is the certificate's, and its tip peaks are python-control's own (tau-rate
    initial_response) and simulate_pof's (the fine grid)."""
    out = tmp_path / "results" / "design"
    out.mkdir(parents=True)
    shutil.copy(files[0], out / "controller.json")
    shutil.copy(files[1], out / "plant.npz")
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "readme"}
    exec(compile(_readme_example(), str(README), "exec"), ns)
    lines = capsys.readouterr().out.split("\n")
    chain = ctrl.designed_for["sensor_chain"]         # the paper's: a current amplifier
    assert lines[0] == f"{chain['label']} | {chain['y']}"
    assert lines[0].startswith("current amplifier (Gc = 100 V s/C) | y_j = Gc dq_j/dt")
    _law_and_rho_as_printed(ns, lines, ctrl)
    at_samples, between = map(float, lines[2].split())
    cert = ctrl.certificate
    assert cert["tap_duration_s"] == 0          # the paper's: an ideal impulse, X0 = E r0
    n = int(0.3 / plant.tau)
    traj = simulate_pof(plant.ss, jnp.asarray(ctrl.K), plant.tau, N=plant.N, n_periods=n,
                        substeps=4, r0=cert["impulse_Ns"])
    w = np.abs(np.asarray(traj.w_tip))
    assert between == pytest.approx(w.max(), rel=1e-9)
    assert at_samples == pytest.approx(w[::plant.N * 4].max(), rel=1e-9)
    assert between >= at_samples


@pytest.fixture(scope="module")
def default_design_out(tmp_path_factory):
    """`jbeam design --out results/design` without --config (in process), as the README's
    interop section runs it: the folder holding results/design/ (controller.json,
    plant.npz, design.json) of the default beam's certified design."""
    from jbeam.cli import main

    root = tmp_path_factory.mktemp("readme")
    assert main(["design", "--out", str(root / "results" / "design")]) == 0
    return root


def _readme_comment(code: str, statement: str) -> str:
    """The comment the README writes after ``statement`` in its example (what it says
    the line prints)."""
    line = next(ln for ln in code.splitlines() if ln.startswith(statement))
    return line.split("#", 1)[1].strip()


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_readme_interop_example_on_the_default_design_it_documents(default_design_out,
                                                                   monkeypatch, capsys):
    """The README's example, verbatim, on the files it names: `jbeam design --out
    results/design` on the default beam, read from the working directory. It prints the
    sensor chain the README's comment says (a charge amplifier), the tap it names (1e-4
    N s, a 0.5 ms half sine); the law wired from the file is the loop's; the loop's
    spectral radius is the certificate's; and its tip peaks are simulate_pof's (the JAX
    simulator, not python-control) from the half sine's end state, at the samples and on
    the fine grid."""
    code = _readme_example()
    monkeypatch.chdir(default_design_out)
    capsys.readouterr()                                  # what the fixture's design printed
    ns = {"__name__": "readme"}
    exec(compile(code, str(README), "exec"), ns)
    lines = capsys.readouterr().out.split("\n")
    ctrl, plant = ns["ctrl"], ns["plant"]
    assert lines[0] == _readme_comment(code, 'print(chain["label"]')
    assert lines[0].startswith("charge amplifier")
    _law_and_rho_as_printed(ns, lines, ctrl)
    assert ctrl.certificate["certified"]
    cert = ctrl.certificate
    assert (cert["impulse_Ns"], cert["tap_duration_s"]) == (1e-4, 5e-4)
    X0 = plant.tap_state(cert["impulse_Ns"], cert["tap_duration_s"])
    from_tap = dataclasses.replace(plant.ss, E=jnp.asarray(X0)[:, None])   # x(0+) = X0
    n = int(0.3 / plant.tau)
    traj = simulate_pof(from_tap, jnp.asarray(ctrl.K), plant.tau, N=plant.N, n_periods=n,
                        substeps=4, r0=1.0)
    w = np.abs(np.asarray(traj.w_tip))
    at_samples, between = map(float, lines[2].split())
    assert between == pytest.approx(w.max(), rel=1e-9)
    assert at_samples == pytest.approx(w[::plant.N * 4].max(), rel=1e-9)
    assert between > at_samples                 # the peak the tau-rate model cannot show


def test_tap_state_is_the_state_the_half_sine_leaves(plant):
    """PofPlant.tap_state against SciPy's solve_ivp of the continuous plant driven by the
    half sine f = (pi r0 / 2T) sin(pi t / T) over [0, T]; an ideal impulse is E r0."""
    from scipy.integrate import solve_ivp

    r0, T = 1e-4, 5e-4
    A, E = plant.ss.A, plant.E[:, 0]
    f = lambda t: np.pi * r0 / (2 * T) * np.sin(np.pi * t / T)
    sol = solve_ivp(lambda t, x: A @ x + E * f(t), (0.0, T), np.zeros(A.shape[0]),
                    method="DOP853", rtol=1e-12, atol=1e-20)
    ref = sol.y[:, -1]
    assert rel_err(plant.tap_state(r0, T), ref) < 1e-8
    np.testing.assert_array_equal(plant.tap_state(r0), E * r0)
    with pytest.raises(ValueError, match="duration"):
        plant.tap_state(r0, -1e-3)


# --- what `jbeam design --out` writes, loaded (the paper's beam and a 0.30 m one) ----------

LONG_BEAM = """[beam]
length = 0.30
n_elements = 12

[patches]
actuator_centres = [0.0125, 0.0375]
sensor_centres = [0.0875, 0.1625]
length = 0.025
"""


@pytest.mark.slow
@pytest.mark.parametrize("beam", ["default", "0.30 m"])
def test_design_out_files_load_as_the_certified_loop(beam, tmp_path, request):
    """`jbeam design --out DIR` (in process): controller.json and plant.npz load into
    python-control objects of the certified gain - K bit for bit as written, its
    spectral norm design.json's norm_K, the lifted loop's spectral radius the
    certificate's and design.json's rho_K - and the fine-grid response of design.json's
    case (an ideal impulse on a sampling instant) peaks where simulate_pof's did."""
    from jbeam.cli import main

    if beam == "default":                       # the README test's run, made once
        d = request.getfixturevalue("default_design_out") / "results" / "design"
    else:
        (tmp_path / "long.toml").write_text(LONG_BEAM)
        d = tmp_path / "d"
        assert main(["design", "--out", str(d), "--config", str(tmp_path / "long.toml")]) == 0
    ctrl, plant = load_controller(d / "controller.json"), load_plant(d / "plant.npz")
    res = json.loads((d / "design.json").read_text())
    assert {"tip_energy", "tip"} <= set(res["glossary"])     # which G energy is which
    raw = json.loads((d / "controller.json").read_text())
    np.testing.assert_array_equal(ctrl.K_blocks, np.asarray(raw["K_blocks_V_per_V"]))
    assert ctrl.gain_kind.startswith("optimal") and ctrl.certificate["certified"]
    assert np.linalg.norm(ctrl.K, 2) == pytest.approx(res["norm_K"], rel=1e-12)
    assert isinstance(ctrl.gain, control.StateSpace) and ctrl.gain.dt == plant.tau
    assert isinstance(plant.continuous, control.StateSpace)
    loop = lifted_closed_loop(plant, ctrl)
    assert np.abs(loop.poles()).max() == pytest.approx(ctrl.certificate["rho_reduced"],
                                                       rel=1e-9)
    assert ctrl.certificate["rho_reduced"] == pytest.approx(res["rho_K"], rel=1e-12)
    n = int(np.ceil(res["horizon_s"] / plant.tau))
    fine = intersample_response(plant, ctrl, n_periods=min(n, 100), r0=res["r0"],
                                substeps=res["substeps"])
    assert np.abs(fine.outputs[-1]).max() == pytest.approx(res["tip"]["K"]["peak_m"],
                                                           rel=1e-6)


def test_load_controller_reads_the_certified_answer_of_optimize_json(files, ctrl, tmp_path):
    """The README says `jbeam optimize` writes its certified answer in optimize.json
    "(controller format)": load_controller("o/optimize.json") said "not a jbeam
    controller file". Its "best" entry is read, bit for bit; a run that certified
    nothing ("best": null) says so. Reference: the controller file itself."""
    run = {"best": json.loads(Path(files[0]).read_text()), "candidates": [], "winner": 0}
    (tmp_path / "optimize.json").write_text(json.dumps(run))
    got = load_controller(tmp_path / "optimize.json")
    assert got.K.tobytes() == ctrl.K.tobytes() and got.tau == ctrl.tau and got.N == ctrl.N
    (tmp_path / "none.json").write_text(json.dumps({**run, "best": None}))
    with pytest.raises(ValueError, match="certified no design"):
        load_controller(tmp_path / "none.json")
