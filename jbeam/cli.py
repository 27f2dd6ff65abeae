"""The ``jbeam`` command line (SPEC §13).

Every argument is validated before any work starts: the configuration is loaded, output
directories are created and probed for writing, counts and seeds are range-checked and
the run's memory and time are estimated (:mod:`jbeam.limits`). Exit statuses:

* 0 - done;
* 2 - a user mistake or a configuration that cannot be designed: one line on stderr,
  ``jbeam COMMAND: error: ...``, never a traceback; a mistyped command or option is
  argparse's error line with the closest accepted name ("jbeam design: error:
  unrecognized arguments: --outt x; did you mean --out? (see jbeam design --help)"),
  options are never abbreviated (``--step`` is refused, not read as ``--steps``);
* 3 - ``jbeam design`` / ``jbeam optimize`` ran but certified nothing
  (:data:`jbeam.design.certify.EXIT_NOT_CERTIFIED`); the reasons are on stderr;
* 70 - an internal error (a bug in jbeam): one line, and ``--debug`` shows the traceback;
* 130 - interrupted (Ctrl-C, SIGINT), 143 - terminated (SIGTERM); ``jbeam optimize``
  first finishes its current step and writes a consistent checkpoint.

Every number a command prints or writes is finite, or the command fails with one line
(status 2); JSON output is strict (:func:`jbeam.io.controller.dumps`: ``null`` for a
non-finite value). A ``wrote ...`` line lists exactly the files written.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

__all__ = ["main"]


def _enable_x64():
    import jax

    jax.config.update("jax_enable_x64", True)


EXIT_USER = 2
EXIT_INTERNAL = 70
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

_LOADED: dict = {}


def _load(path):
    """The configuration of ``--config path`` (:func:`jbeam.config.default_config` - the
    paper's beam, any tap timing, a charge amplifier - without one), loaded once."""
    from jbeam.config import default_config, load_config
    from jbeam.errors import ConfigError

    if path is not None and not str(path).strip():
        raise ConfigError(f"--config {path!r}: an empty file name; give a TOML file, or omit "
                          "--config for the paper's beam")
    if path not in _LOADED:
        _LOADED[path] = load_config(path) if path is not None else default_config()
    return _LOADED[path]


def _given(path) -> set:
    """The ``(section, key)`` pairs the ``--config`` file sets (empty without one)."""
    from jbeam.config import read_config_file

    if path is None:
        return set()
    return {(s, k) for s, t in read_config_file(path).items() for k in t}


def _dumps(obj, **kwargs) -> str:
    from jbeam.io.controller import dumps

    return dumps(obj, **kwargs)


def _require_finite(values: dict, keys, what: str, hint: str) -> None:
    """Refuse to print a non-finite number: one line naming the first one.

    Raises:
        NonFiniteError: naming ``what``, the key and the ``hint``.
    """
    import math

    import numpy as np

    from jbeam.errors import NonFiniteError

    def numbers(v):
        if isinstance(v, dict):
            for x in v.values():
                yield from numbers(x)
        elif isinstance(v, (list, tuple, np.ndarray)):
            for x in (v.tolist() if isinstance(v, np.ndarray) else v):
                yield from numbers(x)
        elif isinstance(v, (int, float, np.number)) and not isinstance(v, bool):
            yield float(v)

    for key in keys:
        for x in numbers(values.get(key)):
            if not math.isfinite(x):
                raise NonFiniteError(f"{what}: {key} is not finite ({x}); {hint}")


def _wrote(paths) -> None:
    """The ``wrote ...`` line: every path listed exists."""
    paths = [Path(p) for p in paths if Path(p).is_file()]
    if paths:
        print("wrote " + ", ".join(str(p) for p in paths))


_CACHE: dict = {}


def _warm_key(command: str, config) -> str:
    """The compiled shapes a command's run depends on: the mesh, the modes, the patch
    counts and N (another of these compiles again)."""
    p = config.patches
    return (f"{command}-el{config.beam.n_elements}-modes{config.n_modes}-a{p.n_actuators}"
            f"-s{p.n_sensors}-N{config.control.N}")


def _enable_cache(args) -> None:
    """The persistent compilation cache, unless ``--no-cache`` / ``JBEAM_NO_CACHE=1``."""
    from jbeam.compilation_cache import enable_compilation_cache

    path = enable_compilation_cache(disabled=getattr(args, "no_cache", False))
    _CACHE.update(dir=path, warm=False, key=None)   # warm: per command and size, _validate


def _quiet_native_log(args) -> None:
    """Hide XLA's C++ log lines below FATAL unless ``--debug`` or
    ``TF_CPP_MIN_LOG_LEVEL=0``: with the compilation cache on, jaxlib 0.9 logs
    "Assume version compatibility ..." (INFO) and "Loading XLA:CPU AOT result. Target
    machine feature +prefer-no-gather is not supported ... could lead to execution
    errors such as SIGILL" (ERROR, openxla/xla#44565: a tuning flag read as a CPU
    feature, harmless on the machine that wrote the cache) for every executable it reads
    back - 1 168 lines, 2 MB, on stderr in one warm `jbeam design`. These are log lines
    only: a real failure in XLA reaches jbeam as a Python exception, which is reported.
    (jax itself sets ``TF_CPP_MIN_LOG_LEVEL=1`` on import, so only 0 is the user's.)"""
    import os

    if getattr(args, "debug", False) or os.environ.get("TF_CPP_MIN_LOG_LEVEL") == "0":
        return
    try:
        from jax._src.lib import utils

        utils.absl_set_min_log_level(3)
    except (ImportError, AttributeError):   # another jaxlib: its own log level stays
        pass


def _announce_compilation(command: str) -> None:
    """Say on stderr that the first run compiles (and where it is cached), so a long
    first call is not a silent one."""
    path = _CACHE.get("dir")
    if path is None:
        print(f"jbeam {command}: compiling the model, design and simulations as they are "
              "first used (about a minute on a laptop; the compilation cache is off)",
              file=sys.stderr, flush=True)
    elif not _CACHE.get("warm"):
        print(f"jbeam {command}: first run - compiling the model, design and simulations "
              f"(about a minute on a laptop); compiled code is cached in {path}, so later "
              "runs start faster (--no-cache to turn it off)", file=sys.stderr, flush=True)


def _int_in(low: int, high: int):
    """An argparse type: an integer in [low, high]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{value} must be in {low}..{high}")
        return value

    parse.__name__ = "integer"
    return parse


_positive_int = _int_in(1, 10**9)
_MAX_DESIGNS = 100_000_000  # = jbeam.limits.MAX_DESIGNS (not imported: keeps --help fast)
_SCREEN = 64                # = jbeam.limits.OPT_SCREEN (the same)

#: ``--config``: without one every command uses default_config(), not paper_config()
_CONFIG_HELP = ("TOML configuration file (default: jbeam's default problem - the paper's "
                "beam and layout with a 0.5 ms tap landing at any instant, a charge "
                "amplifier and the optimal gain; `jbeam config` prints every value)")

#: what each command does and writes (``jbeam COMMAND --help``)
_DESCRIPTIONS = {
    "modes": "Natural frequencies of the clamped FE beam of the configuration, lowest "
             "first, each with its kind (bending or axial). Writes nothing.",
    "design": "Design and certify a POF controller for the configured beam: the FE model "
              "and its modes, the state space, the output-injection gain G at the target "
              "poles, the LMI gain K and - with [control] gain = \"optimal\" (the "
              "default) - K optimized on the design cost and polished to the exact voltage "
              "limit; then the certificate (stability, worst-phase peak voltage and cost "
              "on the design model and the full-order FE model) and simulations of the "
              "open loop, G and K. Prints a summary (--json: the results as JSON); writes "
              "files only with --out. Exit status 3 when the design is not certified, with "
              "the reasons on stderr.",
    "reproduce": "Reproduce Manjunath & Bandyopadhyay on two tracks - jbeam's FE model of "
                 "the paper's beam, and the paper's printed plant (at the printed tau = 4 "
                 "ms and at 50 ms) - in the paper's own setting (paper_config: an ideal "
                 "tap on a sampling instant, a current amplifier, the LMI gain), not "
                 "jbeam's defaults. Writes DIR/report.md (the paper against jbeam, number "
                 "by number, with the reason for each difference), DIR/results.json and "
                 "six figures DIR/fig_*.png.",
    "optimize": "Search the patch layout, tau and N for the lowest certified design cost. "
                "Starts: a brute force over the layouts of the layout grid (the elements "
                "for element-sized patches, else patch-long cells whose edges lie on the "
                "FE mesh; at most 5000 layouts, each gain optimized); else the base design "
                "and the best of a screen (--screen: structured layouts - a group packed "
                "at the clamp - then random ones). Then Adam on tau and - unless "
                "the brute force saw every layout of the grid - on the patch centres "
                "(element-sized patches through their relaxed coverage, rounded to "
                "elements at the end) at the held deployed gain, N moved by +-1 where "
                "that lowers the loss, a local search around the best start (elements "
                "moved, or on a fine mesh patches shifted by whole elements, then jumps "
                "of a patch anywhere), every candidate ranked by its loss on the mesh, "
                "and certification of the best candidates (the local search's runner-ups "
                "among them; continuous ones with their patch edges moved onto the "
                "mesh). With [control] gain = \"lmi\" "
                "(the paper's route) every stage scores a design by the least-norm "
                "surrogate gain of G, the injection poles are trained too, and each "
                "candidate's gain is the POF LMI at its fixed point. With [robust] spreads "
                "every score is the model family's (one gain on every member) and the "
                "certificate holds on every member. Writes "
                "DIR/optimize.json (the certified answer in controller format, under "
                "\"best\"), DIR/best.toml (loadable with --config), "
                "DIR/optimize_history.png, DIR/optimize_layout.png, "
                "DIR/optimize_response.png (when certified), DIR/checkpoint.json + "
                "checkpoint.npz, where the brute force ran DIR/brute_force.npz, and "
                "DIR/certified.jsonl (each candidate appended the moment it is "
                "certified, with its verdict and reasons). "
                "Exit status 3 when nothing is certified.",
    "sweep": "Random designs around the configuration (patch centres and injection-pole "
             "damping targets, at the configured tau) through the batched differentiable "
             "pipeline, each with the deployed gain of [control] gain, timed; prints the "
             "throughput and the best rows, feasible first (--json: as JSON); --certify K "
             "certifies the best K. Writes nothing.",
    "config": "The effective configuration as TOML, each value with its unit and where "
              "it came from (file, default, derived), loadable with --config; --keys: "
              "every key as a Markdown table (the README's). Writes nothing.",
}


def _did_you_mean(word: str, candidates) -> str | None:
    """The candidate closest to a mistyped ``word`` (difflib, on the names without their
    leading dashes, ratio >= 0.6), or None where none is close."""
    import difflib

    bare = {c.lstrip("-"): c for c in candidates}
    hit = difflib.get_close_matches(word.lstrip("-"), list(bare), n=1, cutoff=0.6)
    return bare[hit[0]] if hit else None


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2) that suggest the closest name.

    Every parse error is argparse's ``PROG: error: MESSAGE`` on one line of stderr (a
    mistyped command or option adds "did you mean ...?", from difflib), exit status 2.
    Options are never abbreviated (``allow_abbrev=False``): ``--step`` is a mistyped
    ``--steps``, not an abbreviation of it that a later ``--step-size`` would make
    ambiguous.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        import re

        hit = re.search(r"invalid choice: (['\"]?)(.*?)\1 \(choose from", message)
        if hit:
            choices = [c for a in self._actions if a.choices is not None for c in a.choices]
            near = _did_you_mean(hit.group(2), [str(c) for c in choices])
            if near is not None:
                message += f"; did you mean {near!r}?"
        self.exit(EXIT_USER, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

    def option_names(self) -> list[str]:
        """Every option string this parser accepts (``--out``, ``-h``, ...)."""
        return [o for a in self._actions for o in a.option_strings]

    def unrecognized(self, extras: list[str], also=()) -> None:
        """Exit 2 with argparse's "unrecognized arguments" line for ``extras``, each
        option-like one followed by the closest accepted option (of this parser and
        ``also``) where one is close."""
        names = self.option_names() + [o for o in also if o not in self.option_names()]
        words = [t.split("=", 1)[0] for t in extras if t.startswith("-") and len(t) > 1]
        near = [(w, g) for w in words if (g := _did_you_mean(w, names)) is not None]
        message = f"unrecognized arguments: {' '.join(extras)}"
        if near:
            said = [g if len(near) == 1 else f"{g} (for {w})" for w, g in near]
            message += f"; did you mean {', '.join(said)}?"
        self.error(message)


def _cmd_modes(args) -> int:
    import numpy as np

    from jbeam.model.assembly import assemble
    from jbeam.model.modal import modal_model

    config = _load(args.config)   # --n-modes was checked against the DOFs in _validate
    k = config.n_modes if args.n_modes is None else args.n_modes
    n_dof = 3 * config.beam.n_elements
    if not _CACHE.get("warm"):      # a first run compiles the FE chain: say so, not silence
        print(f"jbeam modes: the FE model ({config.beam.n_elements} elements, {n_dof} "
              "DOFs) and its modes; a first run compiles them (seconds)", file=sys.stderr,
              flush=True)
    full = modal_model(assemble(config), None)
    omega = np.asarray(full.omega[:k])
    kinds = ["axial" if a else "bending" for a in np.asarray(full.is_axial[:k])]
    freqs = (omega / (2 * np.pi)).tolist()
    _require_finite({"freqs_hz": freqs}, ["freqs_hz"], "the natural frequencies",
                    _ILL_POSED)
    if args.json:
        print(_dumps({"freqs_hz": freqs, "kinds": kinds, "n_dof": n_dof}))
    else:
        print(f"{'mode':>4}  {'f [Hz]':>12}  {'omega [rad/s]':>14}  kind")
        for i, (f, w, kind) in enumerate(zip(freqs, omega, kinds), 1):
            print(f"{i:>4}  {f:12.4f}  {w:14.4f}  {kind}")
        print(f"({n_dof} DOFs, {config.beam.n_elements} elements)")
    return 0


_ILL_POSED = ("the model is numerically ill-posed for these values - check the [beam], "
              "[faces], [piezo] and [foam] numbers and their units")

#: numbers ``jbeam design`` prints; each must be finite
_DESIGN_NUMBERS = ("freqs_hz", "tau", "rho_G", "rho_K", "rho_full_order", "norm_K",
                   "peak_y", "peak_u_K", "peak_tip_m", "tip_energy", "r0")


def _print_design(res: dict) -> None:
    from jbeam.io.summary import design_summary

    print("\n".join(design_summary(res)))


def _stage_printer(command: str):
    """A progress callback: ``jbeam COMMAND: [i] text (at t s)`` on stderr, t the time
    since the command started when the stage starts (not the stage's duration); a text
    that begins with two spaces (a step within the stage,
    :data:`jbeam.design.evaluate.DETAIL`) is printed indented, unnumbered."""
    import time

    t0, count = time.perf_counter(), [0]

    def say(text: str) -> None:
        at = f"(at {time.perf_counter() - t0:.1f} s)"
        if text.startswith("  "):
            print(f"jbeam {command}:     {text.strip()} {at}", file=sys.stderr, flush=True)
            return
        count[0] += 1
        print(f"jbeam {command}: [{count[0]}] {text} {at}", file=sys.stderr, flush=True)

    return say


def _cmd_design(args) -> int:
    from jbeam.design.certify import EXIT_NOT_CERTIFIED
    from jbeam.design.evaluate import design_config
    from jbeam.io.controller import design_description, write_controller, write_plant
    from jbeam.io.summary import DESIGN_RESULTS_GLOSSARY

    _announce_compilation("design")
    config = _load(args.config)
    res, _, trajs, cd = design_config(config,
                                      saturate=getattr(args, "saturate", False),
                                      with_certificate=True,
                                      progress=_stage_printer("design"))
    _require_finite(res, _DESIGN_NUMBERS, "the design", _ILL_POSED)
    written = []
    if args.out:
        out = _out_dir(args.out, "results/design")
        described = design_description(cd if cd is not None else config)
        (out / "design.json").write_text(_dumps({**res, "designed_for": described,
                                                 "glossary": DESIGN_RESULTS_GLOSSARY},
                                                indent=1))
        written.append(out / "design.json")
        if cd is not None and cd.K is not None:
            written += [write_controller(cd, out / "controller.json"),
                        write_plant(cd, out / "plant.npz")]
        from jbeam.io.plots import design_figures

        written += design_figures(res, trajs, out)
    if args.json:
        print(_dumps(res))
    else:
        _print_design(res)
        _wrote(written)
    if not res["certified"]:
        print(f"jbeam design: not certified: {'; '.join(res['reasons'])}", file=sys.stderr)
        return EXIT_NOT_CERTIFIED
    return 0


def _cmd_reproduce(args) -> int:
    from jbeam.io.reproduce import reproduce

    _announce_compilation("reproduce")
    reproduce(_out_dir(args.out, "results/paper"), max_periods=args.max_periods)
    return 0


#: default of ``jbeam sweep --distributed-timeout`` [s]
DISTRIBUTED_TIMEOUT = 120.0


def _parse_distributed(spec: str) -> tuple[str, int, int, int] | None:
    """``HOST:PORT,NUM_PROCESSES,PROCESS_ID`` (or ``env`` with ``JAX_COORDINATOR_ADDRESS``,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` set) as (host, port, n, id); None for
    ``env`` without them (a cluster JAX detects itself).

    Raises:
        ConfigError: a malformed spec, naming the part and what is allowed.
    """
    import os

    from jbeam.errors import ConfigError

    form = "'env' or 'HOST:PORT,NUM_PROCESSES,PROCESS_ID' (e.g. 10.0.0.1:8476,2,0)"
    if spec == "env":
        names = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")
        got = [os.environ.get(n) for n in names]
        if not any(got):
            return None
        if not all(got):
            missing = ", ".join(n for n, g in zip(names, got) if not g)
            raise ConfigError(f"--distributed env: {missing} not set (set all three, or "
                              f"give {form})")
        where, parts = "the environment", [got[0], got[1], got[2]]
    else:
        where, parts = repr(spec), spec.split(",")
        if len(parts) != 3:
            raise ConfigError(f"--distributed {spec!r}: expected {form}")
    address, n_text, id_text = (p.strip() for p in parts)
    host, _, port_text = address.rpartition(":")
    if not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"--distributed {where}: the coordinator {address!r} must be "
                          "HOST:PORT with a port in 1..65535")
    try:
        n, pid = int(n_text), int(id_text)
    except ValueError:
        raise ConfigError(f"--distributed {where}: NUM_PROCESSES {n_text!r} and PROCESS_ID "
                          f"{id_text!r} must be integers") from None
    if n < 1:
        raise ConfigError(f"--distributed {where}: NUM_PROCESSES={n} must be >= 1")
    if not 0 <= pid < n:
        raise ConfigError(f"--distributed {where}: PROCESS_ID={pid} must be in 0..{n - 1}")
    return host.strip("[]"), int(port_text), n, pid


def _rendezvous(host: str, port: int, n: int, pid: int, timeout: float, say) -> None:
    """Wait (at most ``timeout`` s, saying so) until all ``n`` processes are up, before
    ``jax.distributed.initialize`` - whose own timeout ends in a native abort with a
    stack dump. Process 0 listens on the coordinator's port (closed again before JAX
    binds it); the others connect, say who they are, and wait for its go.

    Raises:
        ConfigError: one line when the others (or the coordinator) do not come in time.
    """
    import time

    deadline, t0 = time.monotonic() + timeout, time.monotonic()
    if pid == 0:
        _wait_for_peers(host, port, n, timeout, deadline, t0, say)
    else:
        _join_coordinator(host, port, n, pid, timeout, deadline, say)


def _listen(host: str, port: int, n: int):
    """Process 0's listening socket on ``port`` (IPv6 where ``host`` is), polled every
    0.5 s.

    Raises:
        ConfigError: the port cannot be bound.
    """
    import socket

    from jbeam.errors import ConfigError

    srv = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        srv.bind(("", port))
    except OSError as exc:
        srv.close()
        raise ConfigError(f"--distributed: process 0 cannot listen on port {port} "
                          f"({exc.strerror or exc}); choose another port") from None
    srv.listen(n)
    srv.settimeout(0.5)
    return srv


def _peer_id(conn, n: int) -> int | None:
    """The process id a new connection ``conn`` announces (``jbeam N ID``), or None
    (``conn`` closed) when it is not one of ours.

    Raises:
        ConfigError: a peer started with another NUM_PROCESSES.
    """
    from jbeam.errors import ConfigError

    conn.settimeout(5.0)
    try:
        words = conn.recv(64).decode("ascii", "replace").split()
    except OSError:
        conn.close()
        return None
    if len(words) != 3 or words[0] != "jbeam" or not words[2].isdigit():
        conn.close()                  # not one of ours
        return None
    if int(words[1]) != n:
        conn.close()
        raise ConfigError(f"--distributed: process {words[2]} was started "
                          f"with NUM_PROCESSES={words[1]}, this one with {n}")
    return int(words[2])


def _wait_for_peers(host: str, port: int, n: int, timeout: float, deadline: float,
                    t0: float, say) -> None:
    """Process 0's side of :func:`_rendezvous`: accept the ``n - 1`` others (a note
    every 15 s), send each its go, and close every socket again.

    Raises:
        ConfigError: the port cannot be bound, a peer disagrees on NUM_PROCESSES, or
            not all came by ``deadline`` (``time.monotonic``).
    """
    import socket
    import time

    from jbeam.errors import ConfigError

    srv = _listen(host, port, n)
    peers: dict[int, socket.socket] = {}
    say(f"process 0 of {n}: waiting for {n - 1} other process(es) to connect to "
        f"{host}:{port} (timeout {timeout:g} s, --distributed-timeout)")
    next_note = time.monotonic() + 15.0
    try:
        while len(peers) < n - 1:
            now = time.monotonic()
            if now > deadline:
                missing = [i for i in range(1, n) if i not in peers]
                raise ConfigError(
                    f"--distributed: timed out after {timeout:g} s waiting for "
                    f"process(es) {', '.join(map(str, missing))} of {n}: start them "
                    f"with --distributed {host}:{port},{n},ID, or raise "
                    "--distributed-timeout")
            if now > next_note:
                say(f"still waiting for {n - 1 - len(peers)} process(es) "
                    f"({now - t0:.0f} s of {timeout:g} s)")
                next_note = now + 15.0
            try:
                conn, _ = srv.accept()
            except (TimeoutError, BlockingIOError):
                continue
            peer = _peer_id(conn, n)
            if peer is not None:
                peers.setdefault(peer, conn)
        for conn in peers.values():
            conn.sendall(b"go\n")
    finally:
        for conn in peers.values():
            conn.close()
        srv.close()


def _join_coordinator(host: str, port: int, n: int, pid: int, timeout: float,
                      deadline: float, say) -> None:
    """Process ``pid``'s side of :func:`_rendezvous`: connect to process 0 (retrying
    every 0.5 s), say who it is, and return on its go.

    Raises:
        ConfigError: process 0 did not answer by ``deadline`` (``time.monotonic``).
    """
    import socket
    import time

    from jbeam.errors import ConfigError

    say(f"process {pid} of {n}: connecting to process 0 at {host}:{port} (timeout "
        f"{timeout:g} s, --distributed-timeout)")
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise ConfigError(f"--distributed: timed out after {timeout:g} s: process 0 did "
                              f"not answer at {host}:{port} (start it with --distributed "
                              f"{host}:{port},{n},0, or raise --distributed-timeout)")
        try:
            with socket.create_connection((host, port), timeout=min(2.0, left)) as conn:
                conn.sendall(f"jbeam {n} {pid}\n".encode())
                conn.settimeout(max(left, 0.1))
                if conn.recv(16).startswith(b"go"):
                    return
        except OSError:
            pass
        time.sleep(0.5)


def _start_distributed(args) -> None:
    """``jbeam sweep --distributed SPEC``: wait for every process (saying so, with a
    timeout), then start ``jax.distributed`` before any JAX work."""
    import jax

    from jbeam.errors import ConfigError

    timeout = float(args.distributed_timeout)
    say = lambda text: print(f"jbeam sweep: {text}", file=sys.stderr, flush=True)
    parsed = _parse_distributed(args.distributed)
    try:
        if parsed is None:                          # 'env' on a cluster JAX detects
            try:
                jax.distributed.initialize(initialization_timeout=int(max(timeout, 1)))
            except ValueError:
                raise ConfigError(
                    "--distributed env: no cluster detected (SLURM, Open MPI, ...) and "
                    "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID are not "
                    "set: set them, or give HOST:PORT,NUM_PROCESSES,PROCESS_ID") from None
            return
        host, port, n, pid = parsed
        if n > 1:
            _rendezvous(host, port, n, pid, timeout, say)
        jax.distributed.initialize(coordinator_address=f"{host}:{port}", num_processes=n,
                                   process_id=pid,
                                   initialization_timeout=int(max(timeout, 1)))
    except (ValueError, RuntimeError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"--distributed {args.distributed!r}: jax.distributed could not "
                          f"start: {_one_line(exc)}") from None


def _cmd_sweep(args) -> int:
    from jbeam.search.sweep import run_sweep

    res = run_sweep(_load(args.config), args.n_designs, args.seed,
                    certify_top=args.certify, threads=args.threads)
    if res["n_processes"] > 1:
        import jax

        if jax.process_index() != 0:      # every process holds the gathered result
            return 0
    if args.json:
        from jbeam.design.certify import SUMMARY_GLOSSARY

        print(_dumps({**{k: res[k] for k in ("n_designs", "n_feasible", "drawn",
                                             "tau_s", "voltage_limit_V", "compile_s",
                                             "designs_per_s", "best", "top")},
                      "glossary": dict(SUMMARY_GLOSSARY)}))
        return 0
    print(f"{res['n_designs']} designs at tau = {res['tau_s'] * 1e3:g} ms on "
          f"{res['n_devices']} device(s), {res['n_threads']} thread(s): compile "
          f"{res['compile_s']:.1f} s, then "
          f"{res['designs_per_s']:.0f} designs/s; {res['n_feasible']} of "
          f"{res['n_designs']} feasible (ranked first)")
    if res.get("drawn"):
        print(f"designs: {res['drawn']}")
    print(f"{'rank':>4} {'cost':>10} {'rho':>8} {'peak u [V]':>11}  actuators [m]"
          f"        sensors [m]          damping targets        flags")
    for r in res["top"]:
        fmt = lambda v: "[" + ", ".join(f"{x:.4f}" for x in v) + "]"
        if "certified" in r:
            r["flags"] = list(r["flags"]) + ([f"certified {r['certified_cost']:.4g}"]
                                             if r["certified"] else ["not certified"])
        print(f"{r['rank']:>4} {r['cost']:10.4g} {r['rho']:8.5f} {r['peak_u_V']:11.4g}  "
              f"{fmt(r['actuator_centres_m']):<20} {fmt(r['sensor_centres_m']):<20} "
              f"{fmt(r['target_damping']):<22} {','.join(r['flags']) or 'feasible'}")
    print(f"(cost = quadratic + overlap + barrier of jbeam.design.objective with the "
          f"{res['gain']} gain, the value certify reports; tip impulse {res['r0']:g} N s; "
          f"flags: overlap = patches overlap, voltage = peak u over "
          f"{res['voltage_limit_V']:g} V, unstable = rho >= 1, unstable-full = unstable on "
          "the full-order model; --certify K certifies the best K)")
    return 0


def _dask_client(address: str):
    """A dask ``distributed.Client`` on the scheduler at ``address`` (the ``distributed``
    extra), or a one-line error naming the option."""
    from jbeam.errors import ConfigError

    try:
        import distributed
    except ImportError:
        raise ConfigError("--scheduler: dask.distributed is not installed (pip install "
                          "'jbeam[distributed]')") from None
    try:
        return distributed.Client(address, timeout=30)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {address}: no dask scheduler reachable there "
                          f"({type(exc).__name__}: {exc})") from None


def _cmd_optimize(args) -> int:
    from jbeam.design.certify import EXIT_NOT_CERTIFIED
    from jbeam.io.optimize_report import closing_lines, run_optimize
    from jbeam.search.optimize import OptimizeSettings

    settings = OptimizeSettings(steps=args.steps, n_max=args.n_max, starts=args.starts,
                                seed=args.seed, screen=args.screen)
    if args.no_exhaustive:            # no brute force at all (the estimate counts none)
        settings = dataclasses.replace(settings, exhaustive_max=0)
    out = _out_dir(args.out, "results/optimize")
    client = _dask_client(args.scheduler) if args.scheduler else None
    try:
        summary = run_optimize(_load(args.config), out, settings=settings,
                               resume=args.resume, exhaustive=not args.no_exhaustive,
                               given=_given(args.config),
                               executor=None if client is None else client.get_executor())
    finally:
        if client is not None:
            client.close()
    best = summary["best"]
    print("\n".join(closing_lines(summary)))
    _wrote(summary.get("files", []))
    if not best:
        reasons = sorted({r for c in summary["candidates"] for r in c.get("reasons", [])})
        why = "; ".join(reasons) if reasons else (summary["stopped"] or "no candidate reached "
                                                  "certification")
        print(f"jbeam optimize: not certified: {why}", file=sys.stderr)
        return EXIT_NOT_CERTIFIED
    return 0


def _build_parser() -> argparse.ArgumentParser:
    """The ``jbeam`` parser: the global flags and one sub-parser per command, each with
    ``--debug`` and ``--no-cache`` too."""
    parser = _Parser(
        prog="jbeam", description="Periodic-output-feedback vibration control of smart "
        "Timoshenko sandwich beams, differentiable in JAX.")
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("jbeam")
    except PackageNotFoundError:  # running from a source tree
        ver = "unknown"
    parser.add_argument("--version", action="version", version=f"jbeam {ver}")
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of any error (for bug reports)")
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use the persistent JAX compilation cache "
                             "(~/.cache/jbeam/jax; also JBEAM_NO_CACHE=1)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_modes_parser(sub)
    _add_design_parser(sub)
    _add_reproduce_parser(sub)
    _add_optimize_parser(sub)
    _add_sweep_parser(sub)
    _add_config_parser(sub)
    for name, p in sub.choices.items():
        p.description = _DESCRIPTIONS[name]
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of any error (for bug reports)")
        p.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS,
                       help="do not use the persistent JAX compilation cache")
    parser.commands = dict(sub.choices)
    return parser


def _add_modes_parser(sub) -> None:
    """``jbeam modes``: its arguments."""
    p = sub.add_parser("modes", help="natural frequencies of the clamped beam")
    p.add_argument("--config", metavar="F", help=_CONFIG_HELP)
    p.add_argument("--n-modes", type=_positive_int, metavar="K",
                   help="number of modes to list, lowest first, bending and axial "
                        "(default: [model].n_modes)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_modes)


def _add_design_parser(sub) -> None:
    """``jbeam design``: its arguments."""
    p = sub.add_parser("design", help="POF design, certification and closed-loop "
                       "metrics of the configured beam")
    p.add_argument("--config", metavar="F", help=_CONFIG_HELP)
    p.add_argument("--out", metavar="DIR",
                   help="also write DIR/design.json (the results and what the design was "
                        "built for), DIR/controller.json and DIR/plant.npz (the gain and "
                        "the design model, whenever a gain was designed - certified or "
                        "not: controller.json's certificate says which), "
                        "DIR/design_poles.png and DIR/design_response.png")
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument("--saturate", action="store_true",
                   help="also simulate K with the drive clipped at [actuators].voltage_limit")
    p.set_defaults(func=_cmd_design)


def _add_reproduce_parser(sub) -> None:
    """``jbeam reproduce``: its arguments."""
    p = sub.add_parser("reproduce", help="reproduce the paper: report.md, results.json, "
                       "figures")
    p.add_argument("--out", metavar="DIR", default="results/paper",
                   help="output directory (default: results/paper)")
    p.add_argument("--max-periods", type=_int_in(1, 1_000_000), metavar="P",
                   help="cap on the simulated tau periods (quick runs; default: until "
                        "the slowest open-loop mode has decayed to 2 %%, x 1.3, at most "
                        "20000)")
    p.set_defaults(func=_cmd_reproduce)


def _add_optimize_parser(sub) -> None:
    """``jbeam optimize``: its arguments."""
    p = sub.add_parser("optimize", help="layouts by brute force or a screen, then Adam "
                       "on tau (and off-grid patch centres) with N moved by +-1, a local "
                       "search and certification")
    p.add_argument("--config", metavar="F", help=_CONFIG_HELP)
    p.add_argument("--out", metavar="DIR", default="results/optimize",
                   help="output directory (default: results/optimize)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run from DIR/checkpoint.json + "
                        "checkpoint.npz (written from the gradient phase on); a run "
                        "interrupted in the brute force continues from "
                        "DIR/brute_force.npz, with or without --resume")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh: remove DIR's checkpoint, brute_force.npz and "
                        "certified.jsonl of an earlier run first")
    p.add_argument("--steps", type=_int_in(1, 100_000), default=20, metavar="S",
                   help="Adam steps on tau (and centres), each with the gradient at the "
                        "held deployed gain, then the gain re-optimized (default "
                        "20)")
    p.add_argument("--starts", type=_int_in(1, 4096), default=8, metavar="B",
                   help="starts optimized in parallel: the brute force's best layouts, "
                        "else the base design and the best of the --screen (default "
                        "8)")
    p.add_argument("--seed", type=_int_in(0, 2**32 - 1), default=0, metavar="S",
                   help="seed of the screen's random layouts and the random starts "
                        "(default 0; unused where the brute force runs)")
    p.add_argument("--screen", type=_int_in(0, 100_000), default=_SCREEN, metavar="R",
                   help="where the brute force does not run: R layouts (for element-"
                        "sized patches the structured ones - a group packed at the clamp "
                        "- then random ones; else random designs) have their gains "
                        "optimized and the best join the base design as the starts "
                        f"(default {_SCREEN}; 0: unscreened random starts)")
    p.add_argument("--no-exhaustive", action="store_true",
                   help="skip the brute force over element-sized layouts (it seeds the "
                        "starts and is the comparison; without it the starts are the base "
                        "layout and the best of a screen, --screen)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the brute force's and the screen's batches on the dask "
                        "scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786; pip install "
                        "'jbeam[distributed]'); the gradient phase and certification stay "
                        "here. The results are the same")
    p.add_argument("--n-max", type=_int_in(1, 10_000), default=None, metavar="N",
                   help="largest N searched, from nu (default: [control].N)")
    p.set_defaults(func=_cmd_optimize)


def _add_sweep_parser(sub) -> None:
    """``jbeam sweep``: its arguments."""
    p = sub.add_parser("sweep", help="random buildable designs (layouts drawn without "
                       "overlap) through the batched pipeline")
    p.add_argument("--config", metavar="F", help=_CONFIG_HELP)
    p.add_argument("--n-designs", type=_int_in(1, _MAX_DESIGNS), default=1024, metavar="K",
                   help="number of random designs (default 1024)")
    p.add_argument("--seed", type=_int_in(0, 2**32 - 1), default=0, metavar="S",
                   help="random seed, 0..2^32-1 (default 0)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--threads", type=_int_in(1, 1024), default=None, metavar="T",
                   help="compiled batches evaluated at once, one host thread each "
                        "(default: the CPU cores on a one-device CPU backend, else 1)")
    p.add_argument("--certify", type=_int_in(0, 1000), default=0, metavar="K",
                   help="certify the best K rows (full-order check, every arrival phase; "
                        "default 0)")
    p.add_argument("--distributed", metavar="SPEC",
                   help="run under jax.distributed, one process per host: 'env' (from "
                        "JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID or a "
                        "detected cluster) or 'HOST:PORT,NUM_PROCESSES,PROCESS_ID'; every "
                        "process waits (and says so) until all have started, before any "
                        "JAX work; process 0 prints")
    p.add_argument("--distributed-timeout", type=_int_in(1, 86_400),
                   default=int(DISTRIBUTED_TIMEOUT), metavar="S",
                   help=f"seconds to wait for the other processes (default "
                        f"{DISTRIBUTED_TIMEOUT:g})")
    p.set_defaults(func=_cmd_sweep)


def _add_config_parser(sub) -> None:
    """``jbeam config``: its arguments."""
    p = sub.add_parser("config", help="the effective configuration with units, or the keys")
    p.add_argument("--config", metavar="F", help=_CONFIG_HELP)
    p.add_argument("--show", action="store_true",
                   help="print the effective configuration as TOML with units (default)")
    p.add_argument("--keys", action="store_true",
                   help="print every key (type, unit, range, default) as a Markdown table")
    p.set_defaults(func=_cmd_config)


def _check_out(path: str) -> Path:
    """Create the output directory ``path`` and prove it writable, before any work.

    Raises:
        ConfigError: naming the path and the problem.
    """
    import tempfile

    from jbeam.errors import ConfigError

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {path!r} is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".jbeam-probe-"):
            pass
    except FileExistsError:
        raise ConfigError(f"--out {path!r}: a parent of it is a file, not a directory") \
            from None
    except NotADirectoryError:
        raise ConfigError(f"--out {path!r}: a parent of it is a file, not a directory") \
            from None
    except PermissionError:
        raise ConfigError(f"--out {path!r} is not writable (permission denied)") from None
    except OSError as exc:
        raise ConfigError(f"--out {path!r} cannot be written: {exc.strerror or exc}") \
            from None
    return out


def _needs_control_layout(config, what: str) -> None:
    from jbeam.errors import ConfigError

    m, p = config.patches.n_actuators, config.patches.n_sensors
    if m == 0 or p == 0:
        raise ConfigError(f"{what} needs at least one actuator and one sensor; the layout "
                          f"has {m} actuator(s) and {p} sensor(s) ([patches])")
    # a true lower bound of the controllability index: nu m >= n = 2 r
    nu_min = -(-2 * config.n_modes // m)
    return nu_min


def _check_checkpoint_use(args) -> None:
    """``optimize``: ``--resume`` needs a sound checkpoint in ``--out``; without it (or
    ``--overwrite``, which removes the earlier run's search files) an existing checkpoint
    is never replaced.

    Raises:
        ConfigError: one line naming the file and what to do.
    """
    from jbeam.errors import ConfigError

    out = Path(args.out or "results/optimize")
    if args.resume and args.overwrite:
        raise ConfigError("--resume and --overwrite: give one (continue the checkpoint, or "
                          "replace it)")
    present = [out / n for n in ("checkpoint.json", "checkpoint.npz") if (out / n).exists()]
    if args.resume:
        from jbeam.search.optimize import check_checkpoint_files

        check_checkpoint_files(out)
    elif present and not args.overwrite:
        raise ConfigError(f"{present[0]} exists (an earlier run's checkpoint): pass --resume "
                          "to continue it, --overwrite to replace it, or another --out")
    elif args.overwrite:
        # afresh: the earlier run's search state goes (a brute force of the same run
        # would otherwise continue from its finished chunks)
        from jbeam.search.optimize import BRUTE_FORCE_FILE, CERTIFIED_FILE

        for name in ("checkpoint.json", "checkpoint.npz", BRUTE_FORCE_FILE, CERTIFIED_FILE):
            (out / name).unlink(missing_ok=True)


def _check_designable(config, command: str) -> None:
    """Refuse an undamped beam (``[damping]`` alpha = beta = 0: the cost's open-loop scale
    is infinite) and a beam on which no retained mode can be designed (before any work), with
    the reason (:func:`jbeam.control.pof_design.undesignable_reason`): none reached by an
    actuator, none seen by a sensor, all overdamped, or all dying out within tau -
    ``design`` at its tau; ``optimize`` and ``sweep`` at the shortest tau they search
    (tau/4), where a mode must be slow enough to be worth designing.

    Raises:
        ConfigError: one line with the reason and the keys to change.
    """
    from jbeam.control.pof_design import FAST_DECAY, VANISHED_DECAY, undesignable_reason
    from jbeam.design.objective import require_damped
    from jbeam.errors import ConfigError
    from jbeam.model.statespace import build_state_space

    require_damped(config)
    if config.control.designed_modes is not None:
        return
    tau = float(config.control.tau)
    if command == "design":
        ss = build_state_space(config)
        why = undesignable_reason(ss, tau, decay=VANISHED_DECAY)
        if why is None:                     # the delta system's rank test, as design_pof's
            from jbeam.control.pof_design import delta_controllability_index
            from jbeam.errors import SamplingError

            try:
                delta_controllability_index(ss, tau, int(config.control.N))
                _check_sampled_observable(ss, tau, int(config.control.N))
            except SamplingError as exc:
                raise ConfigError(f"[control].tau={tau:g} s with [control].N="
                                  f"{config.control.N}: {exc}") from None
    else:                                   # jbeam.design.objective.default_space
        why = undesignable_reason(build_state_space(config), tau / 4, decay=FAST_DECAY,
                                  tau_name="tau/4 (the shortest tau searched)")
    if why is not None:
        raise ConfigError(f"no mode can be designed: {why}")


def _check_sampled_observable(ss, tau: float, N: int) -> None:
    """The placed modes' ``(Phi_tau, C)`` observability test of
    :func:`jbeam.control.pof_design.design_pof`, before any work (it names the mode and
    the cause: omega_d tau = k pi, a mode gone within tau, or sensors that miss it)."""
    import numpy as np

    from jbeam.control.discretise import check_observable, modal_sampled_systems
    from jbeam.control.pof_design import placeable_modes

    r = int(ss.omega.shape[0])
    idx = np.flatnonzero(placeable_modes(ss, tau))
    states = np.concatenate([idx, r + idx])
    sy = modal_sampled_systems(ss.omega, ss.zeta, ss.B[r:], tau, N)
    check_observable(np.asarray(sy.Phi_tau)[np.ix_(states, states)],
                     np.asarray(ss.C)[:, states], np.asarray(ss.omega)[idx], tau)


def _validate(args) -> None:
    """Every argument of ``args`` checked before any work (SPEC §12, issue 12)."""
    import sys as _sys

    from jbeam.compilation_cache import cache_is_warm
    from jbeam.errors import ConfigError
    from jbeam.limits import ANNOUNCE_SECONDS, check_estimate, estimate

    command = args.command
    if command == "config":
        _load(args.config)
        return
    config = _load(getattr(args, "config", None))
    _CACHE["key"] = _warm_key(command, config)
    _CACHE["warm"] = cache_is_warm(_CACHE.get("dir"), _CACHE["key"])
    kw = {}
    if command == "modes":
        n_dof = 3 * config.beam.n_elements
        if args.n_modes is not None and args.n_modes > n_dof:
            raise ConfigError(f"--n-modes={args.n_modes}: must be <= {n_dof} (the model's "
                              "DOFs)")
    elif command in ("design", "sweep", "optimize"):
        nu_min = _needs_control_layout(config, "this command")
        N = config.control.N
        if command == "design" and N < nu_min:
            raise ConfigError(
                f"[control].N={N}: below the controllability index nu >= ceil(2 n_modes / "
                f"actuators) = {nu_min}; N must be >= nu")
        if command == "optimize":
            n_max = args.n_max if args.n_max is not None else N
            if n_max < nu_min:
                raise ConfigError(
                    f"--n-max={n_max}: below the controllability index nu >= ceil(2 "
                    f"n_modes / actuators) = {nu_min}; the search runs N = nu..n_max")
            kw = {"n_max": n_max, "steps": args.steps, "starts": args.starts,
                  "exhaustive": not args.no_exhaustive}
            _check_checkpoint_use(args)
        if command == "sweep":
            kw = {"n_designs": args.n_designs}
    if getattr(args, "out", None):
        _check_out(args.out)
    if command in ("design", "reproduce"):  # a cold or absent cache: it compiles
        kw = {"compiled": bool(_CACHE.get("warm"))}
    est = estimate(config, command, **kw)
    check_estimate(est)
    if command in ("design", "sweep", "optimize"):      # after the cheap checks: it builds
        _check_designable(config, command)              # the model and its sampled systems
    if est.seconds > ANNOUNCE_SECONDS:
        print(f"jbeam {command}: estimated {est.describe()}", file=_sys.stderr, flush=True)


def _cmd_config(args) -> int:
    from jbeam.config import read_config_file, schema_markdown, show_config

    if args.keys:
        print(schema_markdown(), end="")
        if not args.show:
            return 0
    given = set()
    if args.config:
        given = {(s, k) for s, t in read_config_file(args.config).items() for k in t}
    print(show_config(_load(args.config), given), end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``jbeam`` console script; returns the exit status.

    Never raises for a user mistake (status 2, one line on stderr); an internal error
    is one line (status 70), with the traceback under ``--debug``.
    """
    parser = _build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:                       # named by the command, with its closest option
        sub = parser.commands[args.command]
        sub.unrecognized(extras, also=parser.option_names())
    prog = f"jbeam {args.command}"
    _LOADED.clear()
    restore = _terminate_as_interrupt()
    try:
        status = _run(args, prog)
    except KeyboardInterrupt as exc:      # a signal in the error handling itself
        if args.debug:
            raise
        status = _interrupted(prog, exc)
    finally:
        restore()
    if argv is None and status in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        _exit_now(status)
    return status


def _interrupted(prog: str, exc: BaseException) -> int:
    signum = getattr(exc, "signum", 2)
    try:
        print(f"{prog}: {'terminated' if signum == 15 else 'interrupted'}", file=sys.stderr,
              flush=True)
    except KeyboardInterrupt:
        pass
    return 128 + signum


def _exit_now(status: int) -> None:
    """End an interrupted command-line run at once: flush stdout and stderr, then
    ``os._exit`` - skipping the interpreter's teardown, which can crash (a segfault)
    while XLA's compile and dispatch threads or a native solver are still running
    under the interrupted call. Only for the process's own command line (``argv`` None);
    in-process callers of :func:`main` get the status back."""
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)      # a second Ctrl-C while we flush
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


def _run(args, prog: str) -> int:
    """:func:`main` after parsing: the command and its one-line errors."""
    try:
        _enable_x64()
        _quiet_native_log(args)
        _enable_cache(args)
        from jbeam.errors import JBeamError
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        return _interrupted(prog, exc)
    try:
        if getattr(args, "distributed", None):
            _start_distributed(args)
        _validate(args)
        status = args.func(args)
        from jbeam.compilation_cache import mark_warm
        from jbeam.design.certify import EXIT_NOT_CERTIFIED

        if status in (0, EXIT_NOT_CERTIFIED) and _CACHE.get("key"):   # it ran through
            mark_warm(_CACHE.get("dir"), _CACHE["key"])
        return status
    except JBeamError as exc:
        if args.debug:
            raise
        if hasattr(exc, "signum"):        # jbeam.search.optimize.InterruptedRun: checkpoint saved
            print(f"{prog}: {_one_line(exc)}", file=sys.stderr)
            return 128 + exc.signum
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USER
    except KeyboardInterrupt as exc:
        if args.debug:
            raise
        return _interrupted(prog, exc)
    except MemoryError:
        if args.debug:
            raise
        print(f"{prog}: error: out of memory; reduce [beam].n_elements, [control].N or "
              "--n-designs (limits: README, Configuration)", file=sys.stderr)
        return EXIT_USER
    except OSError as exc:
        if args.debug:
            raise
        where = f" {exc.filename!r}" if getattr(exc, "filename", None) else ""
        print(f"{prog}: error: cannot use{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USER
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback on --debug
        if args.debug:
            raise
        print(f"{prog}: internal error ({type(exc).__name__}: {_one_line(exc)}); this is a "
              "bug in jbeam - rerun with --debug for the traceback and report it",
              file=sys.stderr)
        return EXIT_INTERNAL


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt (so ``jbeam optimize`` saves its
    checkpoint the same way); ``signum`` gives the exit status 128 + signum."""

    def __init__(self, signum: int = 15):
        super().__init__(f"signal {signum}")
        self.signum = signum


def _terminate_as_interrupt():
    """Make SIGTERM behave as Ctrl-C (a :class:`Terminated`, exit 143) while ``main``
    runs, in the main thread only; returns the function that restores the previous
    handler."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise Terminated(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _out_dir(path: str | None, default: str) -> Path:
    """The output directory (validated by :func:`_check_out` before the work)."""
    return _check_out(path or default)
