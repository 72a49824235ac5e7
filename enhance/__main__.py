"""``python -m enhance`` = the ``enhance`` command."""

from enhance.cli import main

if __name__ == "__main__":
    main()
