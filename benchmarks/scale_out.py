"""Issue 18 item 4: scale-out measured - jax.distributed on two processes, and a dask executor.

jbeam's default design problem (:func:`jbeam.config.default_config`: the paper's beam,
the tap at any instant - the phase-averaged cost of SPEC §16 - a charge amplifier, a
0.5 ms tap). Two parts, each printed as a table, run one after the other (never
concurrently) in one invocation:

``dist``
    The batched evaluation (:func:`jbeam.search.sweep.evaluate_designs` with a compiled
    :func:`~jbeam.search.sweep.batch_evaluator`, the code ``jbeam sweep`` runs) of
    ``--designs`` random designs (:func:`~jbeam.search.sweep.random_designs`, one seed)
    on the gain route ``--gain`` (default ``surrogate``: the paper's least-norm
    gradient-path K, the throughput figure of issue 18's other benchmarks; the deployed
    default of ``[control] gain`` is ``optimal``, ~0.1-0.4 s per design - use
    ``--gain optimal`` with far fewer designs to measure it). (a) one fresh process,
    one CPU device (XLA's thread pool over all cores); (b) two fresh processes under
    ``jax.distributed`` with a coordinator on 127.0.0.1, one CPU device each, each
    feeding only its own rows of every chunk and receiving every row back
    (``process_allgather``), as ``jbeam sweep --distributed`` does. Per process: the
    compile time (``lower(...).compile()`` of one chunk), the designs/s over its own rows
    and the whole batch's designs/s, both from the median of ``--repeats`` timed
    evaluations of the whole batch after a warm-up call on the first chunk (compile
    excluded; the two-process time includes the per-chunk all-gather); the largest
    relative difference of every output between (a) and (b). All three processes get
    ``JAX_PLATFORMS=cpu`` and this shell's ``XLA_FLAGS`` without any forced host device
    count.

``dask``
    The host-side LMI gain stage (:func:`~jbeam.search.sweep.lmi_gains`, the
    ``executor=`` stage of the ``lmi`` route: one cvxpy/Clarabel POF design per design)
    on ``--lmi-designs`` designs, serially in this process against a
    ``dask.distributed.Client(LocalCluster(n_workers=2, threads_per_worker=1,
    processes=True)).get_executor()``; both warmed up first (imports, cvxpy
    canonicalisation, JAX's op compiles: one design in this process,
    ``Client.run`` of one design on every worker). designs/s each, per worker (the
    total over 2), and the largest relative difference of the gains.

    python benchmarks/scale_out.py [--designs 16384] [--lmi-designs 64] [--parts dist,dask]
        [--chunk 1024] [--gain surrogate] [--repeats 3] [--seed 0] [--timeout 3600]

(The LMI stage runs with one BLAS thread - ``OPENBLAS_NUM_THREADS`` etc., set here
before NumPy loads unless already set - in this process and in the dask workers.)
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# the LMI is a small conic program: one BLAS thread is its fastest setting, and the
# dask workers (spawned, they inherit this environment) then use one core each
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jbeam.config import default_config  # noqa: E402
from jbeam.design.objective import calibrated_weights, default_space  # noqa: E402
from jbeam.search import sweep  # noqa: E402
from jbeam.search.sweep import (  # noqa: E402
    batch_evaluator,
    evaluate_designs,
    initialize_distributed,
    lmi_gains,
    random_designs,
)


def problem():
    base = default_config()
    return base, calibrated_weights(base), default_space(base)


def rel(a, b):
    """Largest |a - b| / |b| over the entries where b is finite and non-zero."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(b) & (np.abs(b) > 0)
    return float(np.max(np.abs(a[ok] - b[ok]) / np.abs(b[ok]))) if ok.any() else float("nan")


# ---------------------------------------------------------------- part 1: jax.distributed

def worker(args):
    """One evaluation process (``--worker single`` or ``--worker HOST:PORT,N,I``): compile,
    warm up on the first chunk, time the whole batch; outputs to ``--out``, timings as a
    ``RESULT {json}`` line on stdout."""
    if args.worker != "single":
        initialize_distributed(args.worker)         # before any JAX computation
    base, w, space = problem()
    P = random_designs(base, args.designs, args.seed, space=space)   # the same everywhere
    mesh = sweep._mesh()                             # None on one device
    size = sweep._chunk_size(args.designs, args.chunk, mesh)
    first = sweep._to_devices(sweep._padded(P, 0, size)[0], mesh)
    t0 = time.perf_counter()
    ev = batch_evaluator(base, w, space=space, gain=args.gain).lower(first).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(ev(first))                 # warm-up: one chunk
    warm_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):                    # collective: every process alike
        t0 = time.perf_counter()
        out = evaluate_designs(P, base, w, chunk_size=size, evaluator=ev, space=space,
                               gain=args.gain)
        times.append(time.perf_counter() - t0)
    eval_s = float(np.median(times))
    pid = jax.process_index()
    np.savez(Path(args.out) / f"{args.tag}_{pid}.npz", **out)
    # rows fed by this process: its devices' share of every (padded) chunk
    own = args.designs * jax.local_device_count() / jax.device_count()
    print("RESULT " + json.dumps({
        "process": pid, "processes": jax.process_count(), "devices": jax.device_count(),
        "chunk": size, "compile_s": compile_s, "warm_s": warm_s, "eval_s": eval_s,
        "times": times,
        "own_rows": own, "load": os.getloadavg()[0]}), flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    """One CPU device per process: JAX_PLATFORMS=cpu, no forced host device count."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if "xla_force_host_platform_device_count" not in f)
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags}


def _launch(args, spec, tag, out):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", spec, "--tag", tag,
           "--out", out, "--designs", str(args.designs), "--chunk", str(args.chunk),
           "--gain", args.gain, "--seed", str(args.seed), "--repeats", str(args.repeats)]
    log = Path(out) / f"{tag}_{spec.rsplit(',', 1)[-1]}"      # files: no pipe to fill
    with open(f"{log}.out", "w") as so, open(f"{log}.err", "w") as se:
        return subprocess.Popen(cmd, env=_env(), stdout=so, stderr=se, text=True), log


def _collect(procs, timeout):
    """Wait for every worker; on a failure or past ``timeout`` [s] stop the others (a
    lone process of a pair would wait for its peer at the coordinator)."""
    deadline = time.monotonic() + timeout
    while any(p.poll() is None for p, _ in procs):
        failed = any(p.returncode not in (None, 0) for p, _ in procs)
        if failed or time.monotonic() > deadline:
            for p, _ in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
            break
        time.sleep(0.5)
    results = []
    for p, log in procs:
        stdout = Path(f"{log}.out").read_text()
        lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
        if p.returncode != 0 or not lines:
            why = ("ran past --timeout" if time.monotonic() > deadline
                   else f"status {p.returncode}")
            raise SystemExit(f"worker {log.name} failed ({why}):\n"
                             f"{Path(f'{log}.err').read_text()[-3000:]}")
        results.append(json.loads(lines[-1][len("RESULT "):]))
    return sorted(results, key=lambda r: r["process"])


def part_dist(args):
    n = args.designs
    print(f"\n1. jax.distributed on localhost: {n} designs, {args.gain} gain route, "
          f"phase-averaged cost, chunks of {args.chunk} (global), each process one CPU "
          "device", flush=True)
    with tempfile.TemporaryDirectory(prefix="jbeam_scale_out_") as out:
        single = _collect([_launch(args, "single", "single", out)], args.timeout)
        spec = f"127.0.0.1:{_free_port()},2"
        two = _collect([_launch(args, f"{spec},{i}", "two", out) for i in range(2)],
                       args.timeout)
        ref = dict(np.load(Path(out) / "single_0.npz"))
        outs = [dict(np.load(Path(out) / f"two_{i}.npz")) for i in range(2)]
    print(f"median of {args.repeats} timed evaluations of the whole batch per process, "
          "after a warm-up call on the first chunk")
    print(f"{'run':>14} {'process':>8} {'compile [s]':>11} {'rows fed':>9} "
          f"{'own rows [1/s]':>15} {'batch [1/s]':>11} {'load':>5}")
    rows = [("one process", single[0])] + [("two processes", r) for r in two]
    for name, r in rows:
        print(f"{name:>14} {r['process']}/{r['processes']:<6} {r['compile_s']:11.1f} "
              f"{r['own_rows']:9.0f} {r['own_rows'] / r['eval_s']:15.1f} "
              f"{n / r['eval_s']:11.1f} {r['load']:5.1f}", flush=True)
    t1 = single[0]["eval_s"]
    t2 = max(r["eval_s"] for r in two)               # the batch is done when both are
    print(f"total: one process {n / t1:.1f} designs/s, two processes {n / t2:.1f} "
          f"designs/s (x{t1 / t2:.2f})")
    keys = [k for k in ref if np.issubdtype(ref[k].dtype, np.number)]
    diffs = {k: max(rel(o[k], ref[k]) for o in outs) for k in keys}
    same_nonfinite = all(np.array_equal(np.isfinite(o[k]), np.isfinite(ref[k]))
                         for o in outs for k in keys)
    worst = max(diffs, key=lambda k: -np.inf if np.isnan(diffs[k]) else diffs[k])
    print(f"two processes vs one, max relative difference: cost {diffs['cost']:.2e}, "
          f"loss {diffs['loss']:.2e}, worst output {worst} {diffs[worst]:.2e} (over "
          f"{', '.join(keys)}); the same non-finite entries: {same_nonfinite}; both "
          f"processes' gathered outputs compared")
    print(f"  note: {os.cpu_count()} CPU cores here. The two processes share them (each "
          "XLA thread pool sized to all cores), so on a 2-core machine the honest "
          "expectation is ~1x total (a process per host, or per GPU, is what scales); "
          "the per-chunk all-gather of the outputs is in the two-process time.",
          flush=True)


# ---------------------------------------------------------------- part 2: dask executor

def part_dask(args):
    from distributed import Client, LocalCluster

    base, _, space = problem()
    n = args.lmi_designs
    P = random_designs(base, n, args.seed + 1, space=space)
    print(f"\n2. dask.distributed executor: the LMI gain stage (lmi_gains, cvxpy + "
          f"Clarabel per design, host) on {n} designs", flush=True)
    t0 = time.perf_counter()
    lmi_gains(jax.tree_util.tree_map(lambda a: a[:1], P), base, space)
    warm_serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    K_s, why_s = lmi_gains(P, base, space)
    t_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        t_start = time.perf_counter() - t0
        cfg0 = sweep._host_config(P, 0, base, space)
        t0 = time.perf_counter()
        client.run(sweep._lmi_one, cfg0, space.n_max)        # every worker: imports, JIT
        warm_dask = time.perf_counter() - t0
        workers = len(client.scheduler_info()["workers"])
        t0 = time.perf_counter()
        K_d, why_d = lmi_gains(P, base, space, executor=client.get_executor())
        t_d = time.perf_counter() - t0
    ok_s = np.array([y is None for y in why_s])
    ok_d = np.array([y is None for y in why_d])
    both = ok_s & ok_d
    dK = (max(float(np.max(np.abs(K_d[i] - K_s[i])) / np.max(np.abs(K_s[i])))
              for i in np.flatnonzero(both)) if both.any() else float("nan"))
    print(f"{'run':>22} {'warm-up [s]':>11} {'time [s]':>9} {'designs/s':>10} "
          f"{'per worker':>11} {'designed':>9}")
    print(f"{'serial, this process':>22} {warm_serial:11.1f} {t_s:9.1f} {n / t_s:10.2f} "
          f"{n / t_s:11.2f} {ok_s.sum():>5}/{n}")
    print(f"{f'dask, {workers} workers':>22} {warm_dask:11.1f} {t_d:9.1f} {n / t_d:10.2f} "
          f"{n / t_d / workers:11.2f} {ok_d.sum():>5}/{n}")
    print(f"dask vs serial: x{t_s / t_d:.2f}; the same designs failed: "
          f"{bool(np.array_equal(ok_s, ok_d))}; gains, max relative difference "
          f"(max |dK| / max |K| per design) {dK:.2e}; cluster start {t_start:.1f} s "
          f"(not in the times); load {os.getloadavg()[0]:.1f}")
    big = 16384
    print(f"  note: the LMI stage costs ~{t_s / n:.2f} s per design serially here, so "
          f"{big} designs (issue 18's size) would take ~{_duration(big * t_s / n)} "
          f"serially and ~{_duration(big * t_d / n)} on these {workers} workers: it runs "
          "on fewer designs. Each design is an independent host job, so the rate "
          "extrapolates linearly in the designs, and in the workers up to the free cores "
          "(on a 2-core machine two workers are the most that can help; a worker's "
          "per-task overhead - pickling the config, scheduling - is in its time).",
          flush=True)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--designs", type=int, default=16384)
    ap.add_argument("--lmi-designs", type=int, default=64)
    ap.add_argument("--parts", default="dist,dask",
                    help="comma-separated: dist (jax.distributed), dask (executor)")
    ap.add_argument("--chunk", type=int, default=1024,
                    help="designs per compiled call (global, over all processes)")
    ap.add_argument("--gain", default="surrogate", choices=("surrogate", "optimal"),
                    help="the gain route of part dist (lmi: see part dask)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed evaluations of the whole batch per process (median)")
    ap.add_argument("--timeout", type=int, default=3600,
                    help="seconds a worker process may run")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--tag", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    bad = set(parts) - {"dist", "dask"}
    if bad:
        ap.error(f"--parts: unknown {', '.join(sorted(bad))} (dist, dask)")
    print(f"devices: {jax.devices()}; jax {jax.__version__}; {os.cpu_count()} CPU cores; "
          f"load average {os.getloadavg()}", flush=True)
    if "dist" in parts:
        part_dist(args)
    if "dask" in parts:
        part_dask(args)
    print(f"\nload average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()
