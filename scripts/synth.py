"""Render a gesture sequence as a data folder:
``python scripts/synth.py OUT --gesture fist --cameras 3 --frames 25 --size 320x240 --binary``.

Same as ``torchconic synth``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["synth", *sys.argv[1:]]))
