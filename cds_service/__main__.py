"""``python -m cds_service`` runs the ``cds`` command line."""

import sys

from .cli import main

sys.exit(main())
