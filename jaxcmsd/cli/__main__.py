"""`python -m jaxcmsd.cli`: the console script `jaxcmsd` (64-bit mode)."""

import sys

from jaxcmsd_console import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
