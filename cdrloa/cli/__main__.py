"""``python -m cdrloa.cli``: the ``cdrloa`` command."""

import sys

from . import main

sys.exit(main())
