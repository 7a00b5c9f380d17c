#!/usr/bin/env python
"""`python -m contactkit.results.deformable_rigid`: see that module (the code lives in the package, with its tests)."""

import sys

from contactkit.results.deformable_rigid import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
