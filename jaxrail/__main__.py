"""`python -m jaxrail` is the `jaxrail` command."""

import sys

from jaxrail.cli import main

sys.exit(main())
