"""``python -m paper table2 ...`` = ``enhance reproduce table2 ...``."""

from paper.cli import reproduce

if __name__ == "__main__":  # pragma: no cover
    reproduce(prog_name="python -m paper")
