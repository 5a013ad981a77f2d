"""`python -m lga.cli`: the `lga` command."""

import sys

from lga.cli.main import main

sys.exit(main())
