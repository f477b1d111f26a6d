"""``python -m annmpc ...`` runs the same command line as the ``annmpc`` console script."""
import sys

from annmpc.cli import main

sys.exit(main())
