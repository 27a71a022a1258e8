"""``python -m geocond_core.cli``: the same as the ``geocond`` command."""

import sys

from geocond_core.cli import main

sys.exit(main())
