"""The one progress display (toolkit.cli.progress): what it draws on a terminal, and that it is off elsewhere."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from rich.console import Console

import toolkit
from toolkit.cli.common import echo_err
from toolkit.cli.progress import Progress


def _terminal() -> tuple[Console, io.StringIO]:
    buf = io.StringIO()
    return Console(file=buf, force_terminal=True, width=100, color_system=None), buf


def _final_screen(raw: str) -> list[str]:
    """The non-blank lines a terminal shows after `raw` (carriage return, newline, erase line, cursor up)."""
    rows, row, col = [""], 0, 0
    for tok in re.split(r"(\x1b\[[0-9;?]*[A-Za-z]|\r|\n)", raw):
        if tok == "\n":
            row, col = row + 1, 0
            rows += [""] * (row + 1 - len(rows))
        elif tok == "\r":
            col = 0
        elif tok == "\x1b[2K":
            rows[row] = ""
        elif tok == "\x1b[1A":
            row = max(row - 1, 0)
        elif tok and not tok.startswith("\x1b"):
            rows[row] = rows[row][:col].ljust(col) + tok + rows[row][col + len(tok) :]
            col += len(tok)
    return [r for r in rows if r.strip()]


def test_stages_end_full_with_their_times():
    console, buf = _terminal()
    with Progress(console=console) as bars:
        bars.stage("load poses")
        time.sleep(0.02)
        bars.stage("EKF node 1, node 2 and the baseline")
    lines = _final_screen(buf.getvalue())
    assert len(lines) == 2, lines
    for line, label in zip(lines, ["load poses", "EKF node 1, node 2 and the baseline"], strict=True):
        assert line.lstrip().startswith(label)
        assert "━" * 30 in line  # a full bar: no unfinished segment
        assert re.search(r"\d+\.\d\d s$", line.rstrip()), line
    assert float(lines[0].split()[-2]) >= 0.02
    assert "%" not in "".join(lines)  # a stage has no count


def test_counted_bar_shows_count_and_fraction_shows_percent():
    console, buf = _terminal()
    with Progress(console=console) as bars:
        bars.stage("sweep", unit="cells")
        bars.update(1, 4)
        bars.update(4, 4)
        bars.stage("reading")
        bars.fraction(0.5)
    lines = _final_screen(buf.getvalue())
    assert "4/4 cells" in lines[0] and "━" * 30 in lines[0]
    assert "50%" in lines[1] and "━" * 30 not in lines[1]  # left where it got to
    assert "━" * 15 in lines[1]


def test_draws_without_a_thread_and_stderr_lines_go_above_the_bars():
    console, buf = _terminal()
    threads = threading.active_count()
    with Progress(console=console) as bars:
        bars.stage("convert bags to MCAP")
        assert threading.active_count() == threads  # `toolkit fuse` forks its writer only when single-threaded
        echo_err("warning: something to say")
        bars.stage("load poses")
    lines = _final_screen(buf.getvalue())
    assert lines[0] == "warning: something to say"
    assert [line.split()[0] for line in lines[1:]] == ["convert", "load"]


def test_off_a_terminal_draws_nothing_and_does_not_import_rich():
    code = (
        "import sys\n"
        "from toolkit.cli.progress import Progress\n"
        "bars = Progress()\n"
        "bars.stage('x', unit='cells'); bars.update(1, 2); bars.fraction(0.3); bars.close()\n"
        "print(bars.enabled, 'rich' in sys.modules)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(toolkit.__file__).parents[1])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout == "False False\n"
    assert out.stderr == ""


def test_disabled_on_request_even_on_a_terminal():
    assert not Progress(enabled=False).enabled
