import sys

from eventad.cli import main

sys.exit(main())
