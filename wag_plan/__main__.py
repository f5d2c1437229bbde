import sys

from wag_plan.cli import main

sys.exit(main())
