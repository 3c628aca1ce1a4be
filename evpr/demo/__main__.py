"""``python -m evpr.demo``: the demo's command line (``evpr.demo.run.cli``)."""

import sys

from evpr.demo.run import cli

sys.exit(cli())
