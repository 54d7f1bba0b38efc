"""`python -m omnieqa.cli`: the `omnieqa` command."""

from . import main

main()
