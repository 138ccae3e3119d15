"""Render the default hand at rest from 3 cameras: ``python scripts/render_demo.py OUT``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["render", *sys.argv[1:]]))
