import sys

from pieso_hil.cli import main

sys.exit(main())
