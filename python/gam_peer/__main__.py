"""``python -m gam_peer``: the ``gam-peer`` command."""

import sys

from .cli import main

sys.exit(main())
