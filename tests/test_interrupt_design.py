"""Ctrl-C during ``jbeam design`` exits 130 with one line, never a crash (issue 19,
item 7: it segfaulted 3 times in 7).

The reference is the operating system: the exit status of a real ``python -m jbeam
design`` process sent SIGINT at several points of its run (while the model is built,
while the design compiles, inside the gain solver and certification), and SIGTERM once
(143). Slow: each point is a fresh JAX process.
"""

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

pytestmark = pytest.mark.slow

POINTS = [("[1] FE model", 0.3, signal.SIGINT), ("[2] POF design", 1.0, signal.SIGINT),
          ("[2] POF design", 8.0, signal.SIGINT), ("[2] POF design", 25.0, signal.SIGINT),
          ("[2] POF design", 4.0, signal.SIGTERM)]


def _interrupt(tmp_path, marker, delay, signum):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "jbeam", "design", "--out", str(tmp_path / "d")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env,
        # a background shell starts children with SIGINT ignored; a terminal does not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines, seen = [], threading.Event()

    def read():
        for line in proc.stderr:
            lines.append(line)
            if marker in line:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert seen.wait(600), "".join(lines)
    time.sleep(delay)
    finished = proc.poll() is not None
    proc.send_signal(signum)
    try:
        status = proc.wait(300)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("no exit within 300 s of the signal: " + "".join(lines)) from None
    reader.join(10)
    return status, finished, "".join(lines)


@pytest.mark.parametrize("marker, delay, signum", POINTS,
                         ids=[f"{s.name}-{m[:3]}+{d:g}s" for m, d, s in POINTS])
def test_a_signal_during_design_exits_cleanly(tmp_path, marker, delay, signum):
    """Reference: the operating system. A real `jbeam design` process sent SIGINT or
    SIGTERM at each point exits 128 + signum (not a crash), no traceback, and its last
    line is "jbeam design: interrupted" / "terminated"."""
    status, finished, err = _interrupt(tmp_path, marker, delay, signum)
    if finished:
        pytest.skip("the design finished before the signal")
    assert status == 128 + signum, (status, err)          # not -11 (SIGSEGV), not 1
    assert "Traceback" not in err and "Fatal Python error" not in err, err
    word = "interrupted" if signum == signal.SIGINT else "terminated"
    assert err.strip().splitlines()[-1] == f"jbeam design: {word}", err
