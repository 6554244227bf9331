"""Top-level entry point: the same main as ``retnav-collect`` (Hydra overrides accepted)."""

from retnav.cli import collect_main

if __name__ == "__main__":
    collect_main()
