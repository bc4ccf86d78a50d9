"""``--sim``, ``--balm`` and ``--max-pairs``: the registration benchmark's data, for the tools
that diagnose its pairs (gmld_logs/benchmarks/registration_data.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from gmld_logs.benchmarks.defaults import DEFAULT_BALM, DEFAULT_ROOTS


def add_data_options(parser: argparse.ArgumentParser, max_pairs: int) -> None:
    """Data roots (``--sim``), the BALM directory (``--balm``, absent: left out), pairs."""
    parser.add_argument("--sim", type=Path, nargs="*", default=list(DEFAULT_ROOTS))
    parser.add_argument("--balm", type=Path, default=DEFAULT_BALM)
    parser.add_argument("--max-pairs", type=int, default=max_pairs)
