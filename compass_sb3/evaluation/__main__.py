"""``python -m compass_sb3.evaluation``: ``compass eval``."""

from compass_sb3.evaluation.cli import main

# Worker processes import this module again as __mp_main__: only the command itself runs main.
if __name__ == "__main__":
    main()
