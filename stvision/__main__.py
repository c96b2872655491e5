"""``python -m stvision`` runs the command line."""

import sys

from stvision.cli import console_main

sys.exit(console_main())
