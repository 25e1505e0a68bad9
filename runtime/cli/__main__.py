"""``python -m runtime.cli``: the ``sofi-edge`` command."""
import sys

from runtime.cli.main import main

sys.exit(main())
