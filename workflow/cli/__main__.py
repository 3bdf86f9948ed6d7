"""``python -m workflow.cli``: the same as the ``spine-nav`` command."""

import sys

from workflow.cli import main

sys.exit(main())
