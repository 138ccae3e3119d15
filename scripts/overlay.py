"""Draw a fit on its input (PNGs and an MP4 per camera): ``python scripts/overlay.py DATA OUT``.

Same as ``torchconic overlay``."""
import sys

from torchconic.app.cli import console

if __name__ == "__main__":
    sys.exit(console(["overlay", *sys.argv[1:]]))
