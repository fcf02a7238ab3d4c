"""Old path of :mod:`platoon.tools.cli`: ``python -m platoon.cli`` and ``platoon.cli:main``."""

from platoon.tools.cli import app, main

__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
