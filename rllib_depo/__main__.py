"""``python -m rllib_depo``: the same as the ``rllib-depo`` console script."""

import sys

from rllib_depo.tools.cli import main

sys.exit(main())
