"""Thin entry point: `python evaluate.py [overrides]` runs `retnav-evaluate`."""

from retnav.eval.evaluate import main

if __name__ == "__main__":
    main()
