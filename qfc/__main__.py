import sys

from qfc.cli import main

sys.exit(main())
