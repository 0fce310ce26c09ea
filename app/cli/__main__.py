"""``python -m app.cli``: the ``semmap`` command."""

import sys

from app.cli import main

sys.exit(main())
