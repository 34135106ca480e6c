"""``python -m cdp <command>`` (and ``torchrun -m cdp train ...``): the ``cdp`` command."""
from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
