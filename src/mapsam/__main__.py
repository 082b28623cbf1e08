import sys

from mapsam.cli import main

sys.exit(main())
