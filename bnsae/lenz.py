"""The ``lenz`` feature preset lives in :mod:`bnsae.features.lenz`; ``bnsae.lenz`` is that module."""
import sys

from .features import lenz as _lenz

sys.modules[__name__] = _lenz
