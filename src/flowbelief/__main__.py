"""``python -m flowbelief``: the command line (``torchrun ... -m flowbelief train``)."""

from flowbelief.cli import main

main()
