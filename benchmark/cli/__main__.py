"""``python -m scenecl.benchmark.cli``: the ``scenecl`` command."""

import sys

from scenecl.benchmark.cli.entry import main

sys.exit(main())
