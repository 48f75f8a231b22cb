"""``python -m minimal_autoavatar``: see `minimal_autoavatar.cli`."""

import sys

from .cli import main

sys.exit(main())
