"""``python -m companion ...``: the same as the ``companion`` command (for a checkout without the entry point)."""

from companion.cli import main

raise SystemExit(main())
