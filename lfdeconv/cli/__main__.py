import sys

from lfdeconv.cli.app import main

sys.exit(main())
