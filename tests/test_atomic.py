"""toolkit.io.atomic: the one mechanism every output goes through (issue 12 §1-§4), on real files."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from toolkit.errors import InputError, OutputExistsError
from toolkit.io.atomic import atomic_folder, atomic_output, check_not_input, output_group, remove_stale_temps


def test_an_exception_publishes_nothing_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")
    with pytest.raises(OSError), atomic_output(target, force=True) as tmp:
        tmp.write_bytes(b"new, half")
        raise OSError(27, "File too large")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_a_group_commits_together_and_exclusively(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "a.config.toml"
    with pytest.raises(OutputExistsError, match="appeared while this run was writing"):
        with output_group([a, b], force=False) as g:
            g.temp(a).write_bytes(b"mine")
            g.temp(b).write_bytes(b"my config")
            b.write_bytes(b"the other run's")  # another run committed b meanwhile
    assert not a.exists()  # taken back: this run touched nothing
    assert b.read_bytes() == b"the other run's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.config.toml"]
    with output_group([a, b], force=True) as g:
        g.temp(a).write_bytes(b"mine")
        g.temp(b).write_bytes(b"my config")
    assert (a.read_bytes(), b.read_bytes()) == (b"mine", b"my config")


def test_temps_of_dead_processes_are_removed_by_the_next_writer(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".x.mcap.partial-{pid}"
    stale.write_bytes(b"left by kill -9")
    live = tmp_path / f".y.mcap.partial-{os.getppid()}"  # a live process's: kept
    live.write_bytes(b"still writing")
    with atomic_output(tmp_path / "z.toml") as tmp:
        tmp.write_text("z = 1\n")
    assert not stale.exists() and live.exists()
    assert remove_stale_temps(tmp_path) == []


def test_an_output_that_is_an_input_is_refused_by_inode(tmp_path):
    src = tmp_path / "in.mcap"
    src.write_bytes(b"input")
    os.link(src, tmp_path / "other-name.mcap")
    with pytest.raises(InputError, match="is the input"):
        check_not_input([tmp_path / "other-name.mcap"], [src])
    check_not_input([tmp_path / "new.mcap"], [src])  # not there yet: fine


def test_a_new_folder_appears_whole_and_an_old_one_keeps_its_other_files(tmp_path):
    out = tmp_path / "ev"
    with pytest.raises(RuntimeError), atomic_folder(out, ["a.json"]) as stage:
        (stage / "a.json").write_text("{}")
        raise RuntimeError("plots failed")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with atomic_folder(out, ["a.json"]) as stage:
        (stage / "a.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == ["a.json"]
    (out / "notes.txt").write_text("mine")
    with atomic_folder(out, ["a.json"], force=True) as stage:
        (stage / "a.json").write_text('{"new": 1}')
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "notes.txt"]
    assert (out / "a.json").read_text() == '{"new": 1}'
