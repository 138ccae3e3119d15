"""``python -m torchconic``: the same entry point as the installed ``torchconic`` command."""
import sys

from .app.cli import console

sys.exit(console())
