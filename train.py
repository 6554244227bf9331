"""Thin entry point: `python train.py [overrides]` runs `retnav-train`."""

from retnav.model.train import main

if __name__ == "__main__":
    main()
