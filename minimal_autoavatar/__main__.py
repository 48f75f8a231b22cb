"""``python -m minimal_autoavatar``: see `minimal_autoavatar.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
