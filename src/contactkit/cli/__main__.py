"""``python -m contactkit.cli …``: the same as the ``contactkit`` command."""

import sys

from contactkit.cli import main

sys.exit(main())
