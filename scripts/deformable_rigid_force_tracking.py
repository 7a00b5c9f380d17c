#!/usr/bin/env python
"""`python -m contactkit.results.deformable_rigid_force_tracking`: see that module (the code lives in the package, with its tests)."""

import sys

from contactkit.results.deformable_rigid_force_tracking import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
