"""Thin entry point: `python train.py [overrides]` runs `retnav-train`."""

from retnav.cli import train_main as main

if __name__ == "__main__":
    main()
