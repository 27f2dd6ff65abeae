"""Batched sweeps: vmap = loop, chunking, sharding over 4 host devices, executor = serial."""

import dataclasses
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from jbeam.config import paper_config
from jbeam.objective import calibrated_weights, design_loss
from jbeam.sweep import _certify_one, certify_designs, evaluate_designs, random_designs


@pytest.fixture(scope="module")
def setup():
    base = paper_config()
    base = dataclasses.replace(base, patches=dataclasses.replace(base.patches, smoothing=2e-3))
    return base, calibrated_weights(base)


def test_vmapped_equals_python_loop(setup):
    base, w = setup
    P = random_designs(base, 6, seed=3)
    batched = evaluate_designs(P, base, w, chunk_size=6)
    single = jax.jit(lambda p: design_loss(p, base, w)[1])
    for i in range(6):
        one = single(jax.tree_util.tree_map(lambda a: a[i], P))
        for key in ("loss", "tip", "effort", "rho", "peak_u"):
            np.testing.assert_allclose(batched[key][i], one[key], rtol=1e-10, atol=0)


@pytest.mark.slow
def test_chunking_equals_one_batch(setup):
    base, w = setup
    P = random_designs(base, 10, seed=4)
    whole = evaluate_designs(P, base, w, chunk_size=10)
    chunks = evaluate_designs(P, base, w, chunk_size=4)     # 4 + 4 + 2 (padded)
    for key in whole:
        np.testing.assert_allclose(chunks[key], whole[key], rtol=1e-12, atol=0)
    assert chunks["loss"].shape == (10,)


SHARDED = r"""
import jax, json, dataclasses
jax.config.update("jax_enable_x64", True)
import numpy as np
from jbeam.config import paper_config
from jbeam.objective import calibrated_weights
from jbeam.sweep import evaluate_designs, random_designs
base = paper_config()
w = calibrated_weights(base)
P = random_designs(base, 10, seed=5)
a = evaluate_designs(P, base, w, chunk_size=8, shard=True)
b = evaluate_designs(P, base, w, chunk_size=8, shard=False)
print(json.dumps({"devices": jax.device_count(),
                  "diff": max(float(np.max(np.abs(a[k] - b[k]) / (np.abs(b[k]) + 1e-300)))
                              for k in a)}))
"""


@pytest.mark.timeout(300)
def test_sharded_equals_unsharded():
    """In a subprocess with 4 forced host devices, the sharded sweep equals one device."""
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    proc = subprocess.run([sys.executable, "-c", SHARDED], capture_output=True, text=True,
                          env=env, timeout=280)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["devices"] == 4
    assert res["diff"] < 1e-10


@pytest.mark.timeout(300)
def test_executor_equals_serial(setup):
    base, _ = setup
    P = random_designs(base, 2, seed=6)
    from jbeam.objective import config_from_params

    parallel = certify_designs(P, base, max_workers=2)
    for i in range(2):
        cfg = config_from_params(jax.tree_util.tree_map(lambda a: np.asarray(a[i]), P), base)
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(
            cfg.control, tau=float(cfg.control.tau)))
        serial = _certify_one(cfg, np.asarray(cfg.control.target_damping))
        assert parallel[i]["ok"] == serial["ok"]
        if serial["ok"]:
            assert abs(parallel[i]["norm_K"] - serial["norm_K"]) < 1e-6 * serial["norm_K"]
            assert abs(parallel[i]["rho_K"] - serial["rho_K"]) < 1e-9


NO_HANG = r"""
import jax, json, time
jax.config.update("jax_enable_x64", True)
import numpy as np
from jbeam.config import paper_config
from jbeam.objective import LossWeights
from jbeam.sweep import batch_evaluator, evaluate_designs, needs_blocks, random_designs
base = paper_config()
w = LossWeights()
P = random_designs(base, 1024, seed=7)
f = batch_evaluator(base, w)
t0 = time.perf_counter()
out = evaluate_designs(P, base, w, chunk_size=1024, evaluator=f)
print(json.dumps({"n": int(out["loss"].shape[0]), "finite": int(np.isfinite(out["loss"]).sum()),
                  "blocks": needs_blocks(), "s": time.perf_counter() - t0}))
"""


@pytest.mark.timeout(150)
def test_whole_batch_of_1024_does_not_hang():
    """Regression (PITFALLS 10, 14): one compiled call over 1024 designs completes; in a
    subprocess with a timeout, because a deadlocked XLA runtime cannot be interrupted."""
    proc = subprocess.run([sys.executable, "-c", NO_HANG], capture_output=True, text=True,
                          timeout=140)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["n"] == 1024 and res["finite"] > 512


def test_sweep_cli_json(capsys):
    from jbeam.cli import main

    assert main(["sweep", "--n-designs", "20", "--seed", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) == {"n_designs", "compile_s", "designs_per_s", "best"}
    assert res["n_designs"] == 20 and res["designs_per_s"] > 0
    assert np.isfinite(res["best"]["loss"])
