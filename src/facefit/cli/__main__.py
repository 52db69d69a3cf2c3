"""``python -m facefit.cli``: the ``facefit`` command line."""

import sys

from facefit.cli import main

sys.exit(main())
