"""``python -m evoslam.cli``."""

from evoslam.cli import main

main()
