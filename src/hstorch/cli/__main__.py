"""``python -m hstorch.cli``, as ``hst`` (torchrun needs a module)."""

import sys

from . import main

sys.exit(main())
