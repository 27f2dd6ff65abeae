"""Sweeps across processes and executors.

References: the single-process run of the same sweep (two CPU processes under
``jax.distributed`` with a local coordinator must reproduce it), and the serial
``_certify_one`` (a dask.distributed LocalCluster executor must reproduce it).
"""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

WORKER = r"""
import json, sys
from jbeam.search.sweep import initialize_distributed
initialize_distributed(sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, sys.argv[2])
from test_distributed import fe_evaluator, fe_designs
from jbeam.config import paper_config
from jbeam.search.sweep import evaluate_designs, run_sweep
if sys.argv[3] == "fe":
    base = paper_config()
    out = evaluate_designs(fe_designs(base), base, None, chunk_size=4,
                           evaluator=fe_evaluator(base))
    res = {k: v.tolist() for k, v in out.items()}
else:
    res = run_sweep(paper_config(), 10, 3, chunk_size=4, top=10)["top"]
print("RESULT " + json.dumps({"process": jax.process_index(), "devices": jax.device_count(),
                             "res": res}))
"""


def fe_designs(base):
    from jbeam.search.sweep import random_designs

    return random_designs(base, 10, seed=3)


def fe_evaluator(base):
    """A light batch function (FE + modes per design) for the distribution machinery."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from jbeam.config import Patches
    from jbeam.model.assembly import assemble
    from jbeam.model.modal import modal_model

    lo, hi = base.patches.length / 2, base.beam.length - base.patches.length / 2
    sq = lambda raw: lo + (hi - lo) * jax.nn.sigmoid(raw)

    def one(p):
        cfg = dataclasses.replace(base, patches=Patches(
            sq(p.actuator), sq(p.sensor), base.patches.length, base.patches.smoothing))
        omega = modal_model(assemble(cfg), 3).omega
        return {"loss": jnp.sum(omega), "omega1": omega[0]}

    return jax.jit(jax.vmap(one))


SINGLE_SWEEP = r"""
import json
import jax
jax.config.update("jax_enable_x64", True)
from jbeam.config import paper_config
from jbeam.search.sweep import run_sweep
print("RESULT " + json.dumps(run_sweep(paper_config(), 10, 3, chunk_size=4, top=10)["top"]))
"""


def _env(xla_defaults: bool = False) -> dict:
    """One CPU device per process (no forced host device count). ``xla_defaults``: XLA's
    default code generation, not the cheap-compile flags of tests/conftest.py: under
    those, the whole pipeline on one device and on two processes differs by 5e-11
    relative on the barrier-dominated designs (loss ~1e6), which the 1e-12 comparison
    below is too tight for; at XLA's defaults it holds, as it always did."""
    flags = "" if xla_defaults else " ".join(
        f for f in os.environ.get("XLA_FLAGS", "").split()
        if "xla_force_host_platform_device_count" not in f)
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags}


def _run_two(mode, *, xla_defaults: bool = False):
    here = os.path.dirname(os.path.abspath(__file__))
    spec = f"127.0.0.1:{_free_port()},2"
    # the in-process reference of the "fe" mode is compiled with this process's XLA
    # flags, and a bitwise-close comparison needs the same code generation
    env = _env(xla_defaults)
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, f"{spec},{i}", here, mode],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=280)
        assert p.returncode == 0, err[-3000:]
        line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")][-1]
        results.append(json.loads(line[len("RESULT "):]))
    assert sorted(r["process"] for r in results) == [0, 1]
    assert all(r["devices"] == 2 for r in results)
    return [r["res"] for r in results]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(240)   # two JAX starts + compiles; 60 s timed out at load 14-18
def test_two_process_evaluation_equals_single_process():
    """Two CPU processes, one device each, a local coordinator: each contributes its own
    rows (make_array_from_process_local_data), both get every design's result
    (process_allgather), equal to the single-process evaluation; 10 designs in chunks
    of 4 (padding included)."""
    from jbeam.config import paper_config
    from jbeam.search.sweep import evaluate_designs

    results = _run_two("fe")
    base = paper_config()
    single = evaluate_designs(fe_designs(base), base, None, chunk_size=4,
                              evaluator=fe_evaluator(base))
    for res in results:
        for key, ref in single.items():
            np.testing.assert_allclose(res[key], ref, rtol=1e-13, atol=0)


@pytest.mark.slow
# three fresh processes, each compiling the whole pipeline at XLA's defaults: 300 s ran
# out at load 5-6
@pytest.mark.timeout(600)
def test_two_process_sweep_equals_single_process():
    """The whole-pipeline run_sweep (what ``jbeam sweep --distributed`` runs) on two
    processes: every design's loss, rho and ranking equal the single-process sweep."""
    results = _run_two("sweep", xla_defaults=True)
    # the reference in a fresh process too, at XLA's default code generation (_env)
    proc = subprocess.run([sys.executable, "-c", SINGLE_SWEEP], capture_output=True,
                          text=True, env=_env(xla_defaults=True), timeout=290)
    assert proc.returncode == 0, proc.stderr[-3000:]
    single = json.loads([ln for ln in proc.stdout.splitlines()
                         if ln.startswith("RESULT ")][-1][len("RESULT "):])
    for res in results:
        assert [row["index"] for row in res] == [row["index"] for row in single]
        for row, ref in zip(res, single):
            for key in ("loss", "rho", "tip", "peak_u_V"):
                assert row[key] == pytest.approx(ref[key], rel=1e-12, abs=0), key


def test_distributed_flag_rejects_a_malformed_spec(capsys):
    """Reference: the documented spec format; a bad one is a usage error (status 2)."""
    from jbeam.cli import main

    try:                        # argparse exits; the CLI's own spec check returns
        status = main(["sweep", "--distributed", "nohost", "--n-designs", "2"])
    except SystemExit as exc:
        status = exc.code
    assert status == 2
    assert "--distributed" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_certify_through_dask_local_cluster():
    """A dask.distributed LocalCluster (scheduler + one worker with two threads, in this
    process so that the test stays short) as the executor gives the serial
    certification's results."""
    distributed = pytest.importorskip("distributed")
    import dataclasses

    import jax

    from jbeam.config import paper_config
    from jbeam.design.objective import config_from_params
    from jbeam.search.sweep import _certify_one, certify_designs, random_designs

    base = paper_config()
    P = random_designs(base, 1, seed=6)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        results = certify_designs(P, base, executor=client.get_executor())
    assert len(results) == 1
    for i, res in enumerate(results):
        cfg = config_from_params(jax.tree_util.tree_map(lambda a: np.asarray(a[i]), P), base)
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(
            cfg.control, tau=float(cfg.control.tau)))
        with jax.numpy_dtype_promotion("standard"):   # as in the workers
            serial = _certify_one(cfg, np.asarray(cfg.control.target_damping))
        assert serial["ok"], serial["reasons"]          # the design step ran: numbers
        assert res["ok"] == serial["ok"]
        assert res["norm_K"] == pytest.approx(serial["norm_K"], rel=1e-6)
        assert res["rho_K"] == pytest.approx(serial["rho_K"], abs=1e-9)


def test_the_brute_force_and_the_screen_on_a_dask_local_cluster(tmp_path):
    """Reference: the same brute force in this process (a planted problem: 20 layouts of
    known loss, tests/test_optimize.py). On a dask.distributed LocalCluster's executor
    (one worker, threads, in this process) its chunks give the same ranking, losses and
    gains and the same partial file; the screen's evaluator gives the serial batch's."""
    distributed = pytest.importorskip("distributed")
    from test_optimize import _PlantedProblem

    from jbeam.search import optimize as opt

    serial = opt.brute_force(_PlantedProblem(), 10, block=2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        ex = client.get_executor()
        path = tmp_path / opt.BRUTE_FORCE_FILE
        res = opt.brute_force(_PlantedProblem(), 10, block=2, partial=path, key="k",
                              executor=ex)
        planted = _PlantedProblem()
        params = opt.stack([planted.at_layout(planted.params(), a, s_)
                            for a, s_ in planted.layouts()[:7]])
        got = opt.solved_evaluator(planted, 2, ex)(params, np.full(7, 10))
    assert res["layouts"] == serial["layouts"]
    np.testing.assert_array_equal(res["losses"], serial["losses"])
    np.testing.assert_array_equal(res["K"], serial["K"])
    with np.load(path) as z:
        assert int(z["done"]) == 20
    want = _PlantedProblem().solve(params, np.full(7, 10))
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
