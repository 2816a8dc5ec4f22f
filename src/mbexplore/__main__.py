import sys

from mbexplore.cli import main

sys.exit(main())
