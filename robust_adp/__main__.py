"""`python -m robust_adp`: the `robust-adp` command line."""

from .app.cli import main

if __name__ == "__main__":
    main(prog_name="robust-adp")
