"""``python -m hil.vm build|run|test``: see :mod:`hil.vm.cli`."""

from __future__ import annotations

import sys

from hil.vm.cli import main

sys.exit(main())
