"""What every command shares: one-line errors and warnings, SIGTERM as an interrupt, the fast exit."""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import typer

F = TypeVar("F", bound=Callable[..., Any])


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print `error: message` on one line to stderr and return the Exit to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code)


def echo_err(text: str) -> None:
    """One line to stderr, written to `sys.stderr` as it is at the call: the progress display (cli.progress)
    swaps in its proxy while it draws, so the line lands above its bars (typer's err=True would bypass it)."""
    typer.echo(text, file=sys.stderr)


def warn(message: str) -> None:
    echo_err(f"warning: {message}")


def user_errors(fn: F) -> F:
    """Turn the toolkit's own exceptions (user mistakes, bad input) into a one-line error and exit 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from toolkit.errors import Terminated, ToolkitError, os_error_message

        try:
            return fn(*args, **kwargs)
        except ToolkitError as err:
            raise fail(str(err)) from None
        except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (Terminated): the temporaries are removed by now
            code, word = (143, "terminated") if isinstance(err, Terminated) else (130, "interrupted")
            # the signal may have cut an object short (e.g. numba's compiler mid-build): its finalizer's complaint
            # at exit is not the user's business, the one-line error is
            sys.unraisablehook = lambda _unraisable: None
            raise fail(word, code) from None
        except OSError as err:
            message = os_error_message(err)
            if message is None:
                raise
            raise fail(message) from None

    return wrapper  # type: ignore[return-value]


def terminate_like_interrupt() -> None:
    """SIGTERM raises `Terminated` in the main thread, so it unwinds like Ctrl-C: every temporary output is
    removed and the command ends with `error: terminated`, exit 143."""
    import signal
    import threading

    from toolkit.errors import Terminated

    def on_term(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the clean-up is not interrupted again
        raise Terminated()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, on_term)


def fast_exit(code: int = 0) -> None:
    """End the process now when a `toolkit` command is the program (not a test runner calling it): every
    output is closed and renamed already, and the interpreter's teardown (numba's compiled code, rerun's
    runtime, matplotlib, the sweep's fork server) costs about 0.5 s. TOOLKIT_FAST_EXIT=0 keeps the normal
    exit (e.g. for a profiler's report)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    ours = (spec is not None and spec.name == "toolkit.__main__") or Path(getattr(main, "__file__", "") or "").name == (
        "toolkit"
    )
    if ours and os.environ.get("TOOLKIT_FAST_EXIT", "1") != "0":
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        except OSError:  # a closed pipe: the normal exit reports it
            return
        os._exit(code)
