"""``python -m minimal_autoavatar.course``: see `minimal_autoavatar.course.cli`."""

import sys

from .cli import main

sys.exit(main())
