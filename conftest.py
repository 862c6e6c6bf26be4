"""pytest's set-up for the whole checkout (tests/ and notebooks/).

nbmake starts each notebook's kernel in the notebook's own folder, so a relative path in
``BNSAE_DATA``, ``BNSAE_HOME`` or ``BNSAE_OUT`` would be read from there rather than from where
pytest was started. Such a path means the folder of the command line: it is made absolute
here, before any kernel (or xdist worker) inherits the environment.
"""
import os

from bnsae.artifacts import OUT_ENV
from bnsae.config import DATA_ENV, HOME_ENV

for _name in (DATA_ENV, HOME_ENV, OUT_ENV):
    _value = os.environ.get(_name)
    if _value and not os.path.isabs(os.path.expanduser(_value)):
        os.environ[_name] = os.path.abspath(os.path.expanduser(_value))
