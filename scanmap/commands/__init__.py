"""Sub-commands of the ``scanmap`` CLI, one module each (see :mod:`scanmap.cli`)."""
