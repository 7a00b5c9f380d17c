#!/usr/bin/env python
"""`python -m contactkit.results.tacgraph`: see that module (the code lives in the package, with its tests)."""

import sys

from contactkit.results.tacgraph import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
