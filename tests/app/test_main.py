"""``python -m torchconic``, ``python -m torchconic.app.cli`` and the installed command all run ``console()``."""
import configparser
import importlib
import os
import subprocess
import sys

import pytest

from torchconic.app import cli

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Runs MODULE as ``python -m MODULE --help`` does, with the allocator setting that only console() applies
# replaced by a marker line.
PROBE = """
import runpy, sys
import torchconic.app.allocator as allocator
allocator.keep_freed_memory = lambda: print("console() ran") or True
module, sys.argv = sys.argv[1], [sys.argv[1], "--help"]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def python(*args):
    """``python ARGS`` on this checkout: the finished process."""
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)


def test_python_dash_m_torchconic_is_the_command():
    proc = python("-m", "torchconic", "--help")
    assert proc.returncode == 0 and proc.stdout.startswith("usage: torchconic ") and proc.stderr == ""
    for command in ("render", "synth", "fit", "overlay", "evaluate", "demo"):
        assert command in proc.stdout


@pytest.mark.parametrize("module", ["torchconic", "torchconic.app.cli"])
def test_module_entry_point_prints_no_traceback(tmp_path, module):
    proc = python("-m", module, "fit", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))
    assert proc.returncode == 2
    assert proc.stderr == f"torchconic: error: {tmp_path / 'missing'}: no such data folder\n"
    assert proc.stdout == ""


@pytest.mark.parametrize("module", ["torchconic", "torchconic.app.cli"])
def test_python_dash_m_goes_through_console(module):
    proc = python("-c", PROBE, module)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("console() ran\nusage: torchconic ")


def test_the_console_script_is_console():
    config = configparser.ConfigParser()
    config.read(os.path.join(ROOT, "setup.cfg"))
    scripts = dict(line.replace(" ", "").split("=") for line in
                   config["options.entry_points"]["console_scripts"].strip().splitlines())
    module, function = scripts["torchconic"].split(":")
    assert getattr(importlib.import_module(module), function) is cli.console
