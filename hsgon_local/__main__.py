import sys

from hsgon_local.cli import main

sys.exit(main())
