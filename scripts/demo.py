"""Synthesise, fit, evaluate and draw a short 3-camera sequence: ``python scripts/demo.py OUT``.

Same as ``torchconic demo``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["demo", *sys.argv[1:]]))
