import sys

from rlfoundations.cli import main

sys.exit(main())
