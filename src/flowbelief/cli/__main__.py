"""``python -m flowbelief.cli``: the command line (as ``python -m flowbelief``)."""

from flowbelief.cli import main

main()
