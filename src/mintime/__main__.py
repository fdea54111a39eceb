import sys

from mintime.cli import main

sys.exit(main())
