"""`gmld dataset sim` (the same options), under the path that gmld_logs/model/data_roots.py and
the training configurations' headers name."""

from __future__ import annotations

import sys

from gmld_logs.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["dataset", "sim", *sys.argv[1:]]))
