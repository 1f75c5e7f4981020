"""`python -m disagg.train ...` is `disagg train ...` (the form torchrun launches on every node)."""

import sys

from disagg.cli import main

if __name__ == "__main__":
  sys.exit(main(["train", *sys.argv[1:]]))
