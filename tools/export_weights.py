"""`gmld weights export RUN [CHECKPOINT ...] [--out FILE]`, under the path that tools/bench.py and
gmld_logs/model/train.py name; `--checkpoint A B` is taken as the checkpoints A B."""

from __future__ import annotations

import sys

from gmld_logs.cli.main import main

if __name__ == "__main__":
    args = [a.removeprefix("--checkpoint=") for a in sys.argv[1:] if a != "--checkpoint"]
    sys.exit(main(["weights", "export", *args]))
