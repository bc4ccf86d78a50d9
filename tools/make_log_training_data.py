"""`gmld dataset logs` (the same arguments), under the path that gmld_logs/model/data_roots.py
and the training configurations' headers name."""

from __future__ import annotations

import sys

from gmld_logs.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["dataset", "logs", *sys.argv[1:]]))
