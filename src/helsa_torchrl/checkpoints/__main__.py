"""`python -m helsa_torchrl.checkpoints`: the table of the shipped checkpoints."""

from . import main

main()
