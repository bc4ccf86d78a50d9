"""The benchmark's default inputs and choices (no heavy imports: the CLI's help reads them).

Paths are relative to the directory the command runs in (the repository root).
"""

from __future__ import annotations

from pathlib import Path

DEFAULT_ROOTS = (Path("data/val"),)
DEFAULT_BALM = Path("../shared/data/balm_realworld")
DEFAULT_REAL = Path("../shared/data/real_scans")
#: How ``--orient`` turns every cloud about its sensor before describing it.
ORIENTATIONS = ("sensor", "random-yaw", "true-yaw", "true-level", "true-world")
