"""``python -m jaxslam``: the command-line tool."""

import sys

from jaxslam.cli import main

sys.exit(main())
