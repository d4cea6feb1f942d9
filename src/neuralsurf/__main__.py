import sys

from neuralsurf.cli import main

sys.exit(main())
