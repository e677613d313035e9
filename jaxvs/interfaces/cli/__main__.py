"""``python -m jaxvs.interfaces.cli``: the ``jaxvs`` command line."""

import sys

from jaxvs.interfaces.cli import main

if __name__ == "__main__":
    sys.exit(main())
