"""The one progress display of every command: rich.progress bars on stderr, drawn only on a terminal.

Off a terminal (pipes, files, tests) every method does nothing and rich is not imported (~0.1 s), so
the output of those runs stays as it is. The display never starts a refresh thread: it redraws when it
is told something (at most ten times a second), which keeps `toolkit fuse` free to fork its .rrd writer
(it forks only while the process has a single thread). While it draws, lines written to sys.stderr (see
`common.echo_err`) appear above the bars.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rich.console import Console

_REDRAW_S = 0.1  # shortest time between two redraws caused by `update`


def _columns() -> tuple:
    """Label, bar, count (n/total unit or percent, once counted) and time (final, running, or '...' while a
    stage runs: there is no refresh thread to tick it)."""
    from rich.progress import BarColumn, ProgressColumn, TextColumn
    from rich.text import Text

    class _Count(ProgressColumn):
        def render(self, task: Any) -> Text:
            if not task.fields.get("counted"):
                return Text("")
            unit = task.fields.get("unit", "")
            if unit:
                return Text(f"{int(task.completed)}/{int(task.total)} {unit}")
            return Text(f"{task.percentage:3.0f}%")

    class _Time(ProgressColumn):
        def render(self, task: Any) -> Text:
            if task.finished:
                return Text(f"{task.finished_time:.2f} s")
            if task.total is None:
                return Text("...")
            return Text(f"{task.elapsed or 0.0:.1f} s")

    return (TextColumn("  {task.description}"), BarColumn(bar_width=30), _Count(), _Time())


class Progress:
    """Named bars, one after another: `stage` ends the running bar (full, with its time) and starts the next,
    `update` moves the running one; `close` leaves them all on the screen. Usable as a context manager."""

    def __init__(self, enabled: bool = True, console: Console | None = None) -> None:
        """Draw on `console` if given (tests), else on stderr when it is a terminal and `enabled`."""
        self._bars: Any = None
        self._task: Any = None
        self._drawn = 0.0
        if console is None and not (enabled and sys.stderr.isatty()):
            return
        from rich.console import Console
        from rich.progress import Progress as RichProgress

        self._bars = RichProgress(
            *_columns(),
            console=console or Console(stderr=True),
            auto_refresh=False,
            transient=False,
            redirect_stdout=False,  # stdout (results) stays where the user sent it
        )
        self._bars.start()

    @property
    def enabled(self) -> bool:
        return self._bars is not None

    def stage(self, label: str, unit: str = "") -> None:
        """End the running bar and start one named `label` (open-ended until `update` gives it a total)."""
        if self._bars is None:
            return
        self._finish()
        self._task = self._bars.add_task(label, total=None, unit=unit, counted=False)
        self._redraw()

    def update(self, done: float, total: float) -> None:
        """Move the running bar to `done` of `total` (redrawn at most ten times a second, and at the end)."""
        if self._bars is None or self._task is None:
            return
        self._bars.update(self._task, completed=done, total=total, counted=True)
        now = time.perf_counter()
        if done >= total or now - self._drawn >= _REDRAW_S:
            self._redraw(now)

    def fraction(self, frac: float) -> None:
        """`update` for callers that report a fraction in [0, 1]."""
        self.update(min(max(frac, 0.0), 1.0), 1.0)

    def close(self) -> None:
        """End the running bar and stop drawing; what was drawn stays on the screen."""
        if self._bars is None:
            return
        self._finish()
        self._bars.stop()
        self._bars = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _finish(self) -> None:
        """An open-ended bar (a stage) ends full; a counted one keeps where it got to."""
        if self._task is None:
            return
        task = self._bars.tasks[self._task]
        if task.total is None:
            self._bars.update(self._task, total=1, completed=1)
        self._bars.stop_task(self._task)
        self._task = None

    def _redraw(self, now: float | None = None) -> None:
        self._bars.refresh()
        self._drawn = time.perf_counter() if now is None else now
