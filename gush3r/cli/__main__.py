import sys

from gush3r.cli import main

sys.exit(main())
