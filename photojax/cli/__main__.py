import sys

from photojax.cli import main

sys.exit(main())
