"""``python -m lfh_casadi.cli`` is ``lfh``."""

import sys

from lfh_casadi.cli.main import main

sys.exit(main())
