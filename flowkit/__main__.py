"""``python -m flowkit``: the ``flowkit`` command line (as the ``flowkit`` script; torchrun and similar launchers
start modules, not scripts)."""

from flowkit.cli.main import main

if __name__ == "__main__":
    main()
