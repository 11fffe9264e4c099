"""``python -m rheojax.cli``: the ``rheojax`` command."""

from . import entry

entry()
