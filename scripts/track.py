"""Track a data folder frame by frame: ``python scripts/track.py DATA --out OUT [--resume]``.

Same as ``torchconic fit``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["fit", *sys.argv[1:]]))
