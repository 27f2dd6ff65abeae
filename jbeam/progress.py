"""A progress line that suits its stream: redrawn in place on a terminal, one line per
update (rate-limited) in a log file or a pipe.

A terminal gets ``\\r`` + the text, so the bar redraws on one screen line; a stream that
is not a TTY (``jbeam optimize 2> run.log``, a CI log, ``io.StringIO``) would collect every
redraw on one endless line, so it gets one ``\\n``-terminated line per update instead, at
most one every ``interval`` seconds (the first and the last update always).
"""

from __future__ import annotations

import sys
import time

__all__ = ["ProgressLine", "Heartbeat", "is_terminal", "LOG_INTERVAL"]

#: seconds between two progress lines written to a stream that is not a terminal
LOG_INTERVAL = 10.0


def is_terminal(stream) -> bool:
    """True when ``stream`` is an interactive terminal (``isatty()``)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):     # no isatty, or a closed stream
        return False


class ProgressLine:
    """One progress line on ``stream`` (default: ``sys.stderr`` at each call).

    Args:
        stream: the text stream (None: ``sys.stderr`` when written, so a redirected or
            captured stderr is honoured).
        interval: on a non-terminal stream, the least seconds between two lines (the
            first update and the ``final=True`` one are always written).
        clock: the time source (seconds), for tests.
    """

    def __init__(self, stream=None, *, interval: float = LOG_INTERVAL, clock=time.monotonic):
        self._stream = stream
        self.interval = float(interval)
        self.clock = clock
        self._last = None          # the clock when a line was last written (non-terminal)
        self._open = False         # a terminal line drawn without its newline

    @property
    def stream(self):
        return self._stream if self._stream is not None else sys.stderr

    def update(self, text: str, *, final: bool = False) -> None:
        """Show ``text``: redraw the terminal line, or write a line to a log (rate-limited
        unless ``final``). ``final``: the last update, which also ends a terminal line."""
        out = self.stream
        if is_terminal(out):
            print(f"\r{text}", end="\n" if final else "", file=out, flush=True)
            self._open = not final
            return
        now = self.clock()
        if final or self._last is None or now - self._last >= self.interval:
            print(text, file=out, flush=True)
            self._last = now

    def close(self) -> None:
        """End a terminal line drawn in place (nothing to do on a log)."""
        if self._open:
            print(file=self.stream, flush=True)
            self._open = False


class Heartbeat:
    """A context manager that says, every ``every`` seconds, that ``label`` is still
    running (``"label: still running (20 s)"``), on ``stream`` (default ``sys.stderr``),
    from a daemon thread, until the block ends - for the spans a command cannot report
    from inside (a first call that compiles, one long solver call). Off when
    ``enabled`` is False.

    Args:
        label: what is running, in words.
        every: seconds between two lines (the first after ``every`` seconds: a span
            shorter than that prints nothing).
        stream, clock: the text stream and the time source (tests).
    """

    def __init__(self, label: str, *, every: float = LOG_INTERVAL, enabled: bool = True,
                 stream=None, clock=time.monotonic):
        import threading

        self.label, self.every, self.enabled = label, float(every), bool(enabled)
        self._stream, self.clock = stream, clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self.beats = 0

    def _beat(self) -> None:
        t0 = self.clock()
        while not self._stop.wait(self.every):
            self.beats += 1
            out = self._stream if self._stream is not None else sys.stderr
            print(f"{self.label}: still running ({self.clock() - t0:.0f} s)", file=out,
                  flush=True)

    def __enter__(self) -> Heartbeat:
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self.enabled:
            self._thread.join()
