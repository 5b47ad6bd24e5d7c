"""``python -m dragonfly_addon.core.cli``: the ``dragonfly`` command line."""

import sys

from .commands import main

sys.exit(main())
