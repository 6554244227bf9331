"""Thin entry point: `python evaluate.py [overrides]` runs `retnav-evaluate`."""

from retnav.cli import evaluate_main as main

if __name__ == "__main__":
    main()
