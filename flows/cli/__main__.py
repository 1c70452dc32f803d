"""`python -m flows.cli`: the `lift3d` command."""

import sys

from flows.cli import main

sys.exit(main())
