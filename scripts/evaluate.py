"""3D joint errors of a fit: ``python scripts/evaluate.py OUT --truth DATA/ground_truth.jsonl``.

Same as ``torchconic evaluate``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["evaluate", *sys.argv[1:]]))
