"""``python -m dragonfly_addon.core``: the ``dragonfly`` command line (see :mod:`.cli`)."""

import sys

from .cli import main

sys.exit(main())
