import sys

from scanmap.cli import main

sys.exit(main())
