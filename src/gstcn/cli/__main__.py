"""`python -m gstcn.cli ...` (the DDP test and launchers that start `python -m`) is `gstcn ...`."""
import sys

from . import main

sys.exit(main())
