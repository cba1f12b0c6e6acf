import sys

from mgslam.cli.main import main

sys.exit(main())
