"""``python -m photojax``: the ``photojax`` console script."""
import sys

from photojax.cli import main

if __name__ == "__main__":  # not when a worker process (multiprocessing spawn) imports it
    sys.exit(main())
