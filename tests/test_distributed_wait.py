"""``jbeam sweep --distributed``: every process waits for the others, saying so, and a
peer that never comes is one line after ``--distributed-timeout`` seconds (issue 19,
item 7), never JAX's own 300 s of silence and a native abort.

References: the clock (the wait ends within a few seconds of the timeout) and
``jax.process_count()`` in two real processes that meet.
"""

import contextlib
import io
import os
import socket
import subprocess
import sys
import textwrap
import time

import pytest


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _main(argv):
    from jbeam.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = main(argv)
    return status, err.getvalue()


@pytest.mark.parametrize("pid", [0, 1])
def test_a_peer_that_never_comes_times_out_with_one_line(pid):
    """Process 0 waits for process 1 (and process 1 for process 0): it says it is waiting,
    then, after the 2 s timeout, one error line naming what to do; exit 2."""
    port = _free_port()
    t0 = time.monotonic()
    status, err = _main(["sweep", "--n-designs", "4", "--distributed",
                         f"127.0.0.1:{port},2,{pid}", "--distributed-timeout", "2"])
    elapsed = time.monotonic() - t0
    lines = err.strip().splitlines()
    assert status == 2, err
    assert 2 <= elapsed < 30, elapsed
    assert "Traceback" not in err and len(lines) == 2, err
    assert "waiting for 1 other process" in lines[0] if pid == 0 else \
        "connecting to process 0" in lines[0]
    assert lines[1].startswith("jbeam sweep: error: --distributed: timed out after 2 s")
    assert "--distributed-timeout" in lines[1]


@pytest.mark.parametrize("spec, pattern", [
    ("x", "expected 'env' or 'HOST:PORT,NUM_PROCESSES,PROCESS_ID'"),
    ("h:1,2,5", "PROCESS_ID=5 must be in 0..1"),
    ("h:port,2,0", "the coordinator 'h:port' must be HOST:PORT"),
    ("h:1,two,0", "NUM_PROCESSES 'two' and PROCESS_ID '0' must be integers"),
])
def test_a_malformed_spec_is_one_line_naming_the_option(spec, pattern):
    """A malformed --distributed spec exits 2 with one line that says what is wrong with
    it and no internal function name - against the table's expected words."""
    status, err = _main(["sweep", "--distributed", spec])
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert pattern in err and "_start_distributed" not in err, err


def test_two_processes_meet_and_start_jax_distributed(tmp_path):
    """Two real processes (ids 1 and 0, the peer first): both pass the wait and see
    ``jax.process_count() == 2``."""
    port = _free_port()
    script = textwrap.dedent(f'''
        import sys, types
        import jbeam.cli as cli
        args = types.SimpleNamespace(distributed=f"127.0.0.1:{port},2,{{sys.argv[1]}}",
                                     distributed_timeout=300)
        cli._start_distributed(args)
        import jax
        print("count", jax.process_count(), jax.process_index(), flush=True)
        jax.distributed.shutdown()
    ''')
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
             for i in (1, 0)]
    outs = [p.communicate(timeout=500) for p in procs]     # a loaded 2-core machine
    for (out, err), i in zip(outs, (1, 0)):
        assert f"count 2 {i}" in out, err[-2000:]
        assert ("waiting for 1 other process" if i == 0 else "connecting to process 0") in err
