"""``python -m powersvc``: the same as the ``powersvc`` console script."""
import sys

from powersvc.cli import main

sys.exit(main())
