"""The bridge's keyboard e-stop, on a real pseudo-terminal (what a person at the robot types on)."""

from __future__ import annotations

import io
import os
import pty
import sys
import termios
import time

import pytest
from polling import wait_for

from robot_bridge.bridge import keyboard_estop
from robot_bridge.safety import SafetyLayer


def test_keys_on_a_terminal_latch_and_release_the_estop(monkeypatch: pytest.MonkeyPatch) -> None:
    master, slave = pty.openpty()
    terminal = os.fdopen(slave, "rb", buffering=0)
    try:
        monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(terminal))
        before = termios.tcgetattr(slave)
        safety, said = SafetyLayer("burger"), []
        with keyboard_estop(safety, said.append):
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # keys arrive one by one
            os.write(master, b"x")  # not an e-stop key
            time.sleep(0.3)
            assert not safety.estopped
            os.write(master, b" ")
            wait_for(lambda: safety.estopped, 3.0, "the SPACE e-stop")
            assert safety.output().v == 0.0 and safety.output().omega == 0.0
            os.write(master, b"r")
            wait_for(lambda: not safety.estopped, 3.0, "the release")
            os.write(master, b"s")
            wait_for(lambda: safety.estopped, 3.0, "the s e-stop")
        assert said == [
            "e-stop engaged from the keyboard (r releases)",
            "keyboard e-stop released",
            "e-stop engaged from the keyboard (r releases)",
        ]
        assert termios.tcgetattr(slave) == before  # the terminal is given back as it was
        safety.set_estop(False, "key")
        os.write(master, b" ")  # after the context: nobody reads keys any more
        time.sleep(0.3)
        assert not safety.estopped
    finally:
        terminal.close()
        os.close(master)


def test_no_terminal_means_no_key_reader(monkeypatch: pytest.MonkeyPatch) -> None:
    read, write = os.pipe()
    monkeypatch.setattr(sys, "stdin", os.fdopen(read, "r"))
    try:
        safety = SafetyLayer("burger")
        with keyboard_estop(safety, print):
            os.write(write, b" ")
            time.sleep(0.3)
            assert not safety.estopped
    finally:
        sys.stdin.close()
        os.close(write)
