"""``python -m hevjax``: the ``hevjax`` command."""

import sys

from ._cli import main

sys.exit(main())
