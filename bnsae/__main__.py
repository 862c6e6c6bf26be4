"""``python -m bnsae``: see :mod:`bnsae.cli`."""
import sys

from .cli import main

sys.exit(main())
