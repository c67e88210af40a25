"""`python -m exelmap` runs the command-line interface (also used by `torchrun -m exelmap`)."""

from exelmap.cli import main

main()
