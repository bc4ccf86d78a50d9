"""`gmld calibrate [WORLD ...] [--data DIR] [--every N]`, under the path that the description of
candidates.scan_context_threshold names; `--worlds A B` is taken as the worlds A B."""

from __future__ import annotations

import sys

from gmld_logs.cli.main import main

if __name__ == "__main__":
    args = [a.removeprefix("--worlds=") for a in sys.argv[1:] if a != "--worlds"]
    sys.exit(main(["calibrate", *args]))
