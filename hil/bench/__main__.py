"""``python -m hil.bench ...``: the bench commands without the ``hil`` front end."""

import sys

from hil.bench.cli import main

sys.exit(main())
