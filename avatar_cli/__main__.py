import sys

from avatar_cli.main import main

sys.exit(main())
