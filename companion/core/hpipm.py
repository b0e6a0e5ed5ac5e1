"""Moved to :mod:`companion.solvers.hpipm`; this name stays for existing imports.

It is the same module object (not a copy), so ``monkeypatch.setattr(companion.core.hpipm, ...)`` and
``companion.core.hpipm.library.cache_clear()`` act on what the solver uses.
"""

import sys

from companion.solvers import hpipm as _hpipm

sys.modules[__name__] = _hpipm
