#!/usr/bin/env python
"""`python -m contactkit.results.ndcf_probe`: see that module (the code lives in the package, with its tests)."""

import sys

from contactkit.results.ndcf_probe import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
