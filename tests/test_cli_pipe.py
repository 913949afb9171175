"""A command whose standard output is closed under it (``evtele robots | head -1``)
ends quietly with the shell's SIGPIPE status, and only then."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from evtele import cli


def test_a_closed_stdout_pipe_ends_the_command_without_a_traceback():
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the command prints
    proc = subprocess.run(
        [sys.executable, "-m", "evtele", "robots"],
        stdout=write_end,
        stderr=subprocess.PIPE,
        text=True,
        timeout=120,
    )
    os.close(write_end)
    assert proc.returncode == cli.EXIT_STDOUT_CLOSED, proc.stderr
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr


def test_a_broken_pipe_elsewhere_is_not_taken_for_a_closed_stdout(monkeypatch):
    """A socket or a child's pipe that breaks while stdout is fine is an error."""

    def dispatch(argv, start_up_done):
        raise BrokenPipeError(32, "a bus bridge went away")

    monkeypatch.setattr(cli, "_dispatch", dispatch)
    monkeypatch.setattr(cli, "_stdout_pipe_closed", lambda: False)
    with pytest.raises(BrokenPipeError, match="bus bridge"):
        cli.entry()


def test_stdout_closed_is_told_from_an_open_pipe():
    read_end, write_end = os.pipe()
    code = "from evtele import cli; import sys; sys.stderr.write(str(cli._stdout_pipe_closed()))"
    try:
        open_reader = subprocess.run(
            [sys.executable, "-c", code], stdout=write_end, stderr=subprocess.PIPE, text=True
        )
    finally:
        os.close(write_end)
        os.close(read_end)
    assert open_reader.stderr.strip() == "False"
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        closed = subprocess.run(
            [sys.executable, "-c", code], stdout=write_end, stderr=subprocess.PIPE, text=True
        )
    finally:
        os.close(write_end)
    assert closed.stderr.strip() == "True"
