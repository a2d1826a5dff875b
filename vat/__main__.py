"""``python -m vat``: the same command line as ``vat``."""
import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
