"""`python -m softtrack ...` is the same as the `softtrack` command."""
import sys

from softtrack.cli import main

sys.exit(main())
