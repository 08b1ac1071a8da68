"""The ``qlearn`` command: train, collect, compare, sweep, demo, evaluate, plot
(``qlearn.cli.commands``), tabular and gridworld (``qlearn.cli.tabular``), algos, presets
and envs (``qlearn.cli.catalog``).

Every command's flags come from one machinery (``qlearn.cli.flags``). Handlers return an
exit status: bad input (a ConfigError, printed as ``--flag=value: allowed``; a folder,
file or resource the user named; an OS error on a path the user gave) is one line on
stderr and status 2, a divergence or a folder that could not be written once training had
begun 1, a signal 128 + its number. A ``QlearnWarning`` is one line on stderr.

SIGINT and SIGTERM are caught from the first line of ``main``, before the heavy imports
(JAX, Flax): one arriving while they load ends the command with status 128 + its number
once they have loaded, never with a traceback from inside an import. After that a signal
raises ``Interrupted`` (a run's driver takes the signals over and stops at a chunk's end
with a checkpoint), and the console script's watchdog (``console``) ends the process
within about a second whatever the main thread is doing. Help needs neither: the configs whose
fields are the flags import no JAX (``qlearn.agents.configs``), the tabular commands'
flags are built only for those commands, and JAX loads once a command line has parsed.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import time
import warnings

from qlearn.cli.flags import Parser, error_line
from qlearn.experiment import interrupts
from qlearn.errors import (ConfigError, QlearnWarning, RunWriteError, TrainingDiverged,
                           UserError, os_error_message)

__all__ = ["build_parser", "console", "main"]


def build_parser(algo: str = "dqn", command: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command; ``train`` takes the flags of ``algo``'s config. Given
    the ``command`` on the line, the tabular commands' flags are added only when it is one
    of them (building them loads JAX, which no other command's help needs)."""
    from qlearn.cli import catalog, commands, tabular

    from qlearn._version import __version__

    parser = Parser(prog="qlearn", description="Q-learning on JAX.")
    parser.add_argument("--version", action="version", version=f"qlearn {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    commands.add_parsers(sub, algo)
    catalog.add_parsers(sub)
    tabular.add_parsers(sub, flags=command is None or command in tabular.HANDLERS)
    return parser


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM outside a run's driver (which stops at a chunk's end instead)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT and SIGTERM for the whole command. While it starts (imports, parsing) a
    signal is recorded, not raised (a KeyboardInterrupt inside an import leaves
    half-imported modules behind); after ``release`` one raises ``Interrupted`` where the
    main thread is, unless a run's driver has taken the signals over (its StopRequest)."""

    def __init__(self):
        self.signum = None
        self.holding = True
        self.previous = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.holding:
            self.signum = self.signum or signum
        elif not interrupts.defer(signum, frame):  # (a gc callback would drop it)
            raise Interrupted(signum)

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


def _show_warning(message, category, filename, lineno, file=None, line=None,
                  _default=warnings.showwarning):
    if issubclass(category, QlearnWarning):
        print(f"qlearn: warning: {message}", file=sys.stderr)
    elif "persistent compilation cache" in str(message):  # JAX's cache: a damaged entry
        print(f"qlearn: warning: {str(message).splitlines()[0]}; compiled again",
              file=sys.stderr)
    else:
        _default(message, category, filename, lineno, file, line)


def main(argv: list[str] | None = None) -> int:
    """Run one ``qlearn`` command line; returns its exit status (argparse's usage errors
    exit 2 through SystemExit)."""
    with _Signals() as signals:
        argv = sys.argv[1:] if argv is None else list(argv)
        from qlearn.cli import catalog, commands, tabular

        handlers = {**commands.HANDLERS, **tabular.HANDLERS, **catalog.HANDLERS,
                    "completion": _completion}
        try:
            algo = commands.algo_in(argv) if argv[:1] in (["train"], ["compare"]) else "dqn"
        except ConfigError as error:
            print(error_line(error), file=sys.stderr)
            return 2
        args = build_parser(algo, argv[0] if argv else "").parse_args(argv)
        if args.command in commands.HANDLERS:  # help has exited by now: load JAX, Flax
            import qlearn.api  # noqa: F401  (while signals are still held)
        if signals.signum is not None:
            print("qlearn: interrupted", file=sys.stderr)
            return 128 + signals.signum
        signals.holding = False
        with warnings.catch_warnings(), _announcements():
            warnings.simplefilter("always", QlearnWarning)
            warnings.showwarning = _show_warning
            return _run(handlers[args.command], args)


@contextlib.contextmanager
def _announcements():
    """The "qlearn" logger's INFO records (an env's own preset, ...) as ``qlearn: ...``
    lines on stderr while a command runs; Python callers see them as log records."""
    logger = logging.getLogger("qlearn")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("qlearn: %(message)s"))
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _completion(args) -> int:
    """``qlearn completion SHELL``: the completion script of the whole parser (shtab)."""
    try:
        import shtab
    except ImportError:
        raise UserError("qlearn completion needs shtab: pip install 'qlearn[completion]'") \
            from None
    print(shtab.complete(build_parser("dqn"), shell=args.shell))
    return 0


# How long after SIGINT/SIGTERM the command's watchdog waits for the command to end by
# itself before it ends the process (``console``).
WATCHDOG_SECONDS = 0.5


def console() -> None:
    """The ``qlearn`` command itself (the console script, ``python -m qlearn``): ``main``
    in a process that a signal always ends.

    A watchdog thread wakes on every SIGINT/SIGTERM (``signal.set_wakeup_fd``: the C
    handler writes to its pipe even while the main thread is inside XLA, compiling or
    running a chunk, where no Python handler can run) and, unless a run's driver will
    stop at its next chunk's end with a checkpoint, ends the process with 128 + the
    signal's number ``WATCHDOG_SECONDS`` later: a KeyboardInterrupt swallowed by a
    callback, or a compile that would take seconds more, cannot keep the command going.
    An interrupted command leaves through ``os._exit`` once its last line is printed:
    no interpreter shutdown with XLA's threads alive (which can crash the process) and
    no wait for a compile that nobody needs.
    """
    _start_watchdog()
    code = main()
    if isinstance(code, int) and code >= 128:
        _exit(code)
    sys.exit(code)


def _exit(code: int) -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _start_watchdog() -> None:
    read, write = os.pipe()
    os.set_blocking(write, False)
    try:
        signal.set_wakeup_fd(write, warn_on_full_buffer=False)
    except ValueError:  # not the main thread: no watchdog
        return

    def watch():
        while True:
            signum = os.read(read, 1)[0]
            if signum not in (signal.SIGINT, signal.SIGTERM):
                continue
            time.sleep(WATCHDOG_SECONDS)
            # The driver module may still be importing (no run started yet): then its
            # function is missing and nothing will stop at a chunk's end.
            driver = sys.modules.get("qlearn.experiment.driver")
            stopping = getattr(driver, "stopping_at_chunk_end", None)
            if stopping is None or not stopping():
                print("qlearn: interrupted", file=sys.stderr)
                _exit(128 + signum)

    threading.Thread(target=watch, name="qlearn-watchdog", daemon=True).start()


def _run(handler, args) -> int:
    try:
        return handler(args)
    except ConfigError as error:
        _say(error_line(error))
        return 2
    except UserError as error:
        _say(f"qlearn: error: {error}")
        return 2
    except (TrainingDiverged, RunWriteError) as error:
        _say(f"qlearn: error: {error}")
        return 1
    except OSError as error:
        _say(f"qlearn: error: {os_error_message(error)}")
        return 2
    except KeyboardInterrupt as interrupt:
        _say("qlearn: interrupted")
        return 128 + getattr(interrupt, "signum", signal.SIGINT)


def _say(line: str) -> None:
    """Print one line on stderr; a path that is not UTF-8 (its bytes decoded as
    surrogates) is shown with backslash escapes, whatever stream stderr is."""
    print(line.encode("utf-8", "backslashreplace").decode("utf-8"), file=sys.stderr)
