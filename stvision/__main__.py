"""``python -m stvision`` runs the command line."""

import sys

from stvision.cli import main

sys.exit(main())
