"""Thin entry point: `python navigate.py [overrides]` runs `retnav-navigate`."""

from retnav.nav.runner import main

if __name__ == "__main__":
    main()
