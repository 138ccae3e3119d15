"""The process-wide allocator setting of the torchconic command."""
import sys

import pytest

from torchconic.app import cli
from torchconic.app.allocator import keep_freed_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc setting")
def test_keep_freed_memory_takes_on_linux_and_is_repeatable():
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True


def test_keep_freed_memory_is_a_no_op_elsewhere(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert keep_freed_memory() is False


def test_console_sets_the_allocator_then_runs_main(monkeypatch):
    calls = []
    monkeypatch.setattr(cli, "keep_freed_memory", lambda: calls.append("alloc") or True)
    monkeypatch.setattr(cli, "main", lambda argv=None: calls.append(("main", argv)) or 3)
    assert cli.console(["render", "out"]) == 3
    assert calls == ["alloc", ("main", ["render", "out"])]
