"""``python -m fitting.cli``: the ``viscoimpact`` command line."""

import sys

from . import main

sys.exit(main())
