"""`python -m collector.cli`: the msbot command."""
import sys

from .app import main

sys.exit(main())
