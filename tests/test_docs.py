"""Generated docs stay in step with the schemas they are generated from."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "tool", ["gen_table_docs.py", "gen_channel_schemas.py", "gen_merge_config.py"]
)
def test_generated_files_are_current(tool: str) -> None:
    run = subprocess.run(
        [sys.executable, str(ROOT / "tools" / tool), "--check"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stdout + run.stderr


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
HISTORY = re.compile(r"\bsession \d+", re.IGNORECASE)
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_docs_hold_no_history(doc: Path) -> None:
    """Docs are for users: no 'session 12' diary references (history belongs in commits)."""
    found = [m.group(0) for m in HISTORY.finditer(doc.read_text())]
    assert not found, f"{doc.name}: history references {found[:5]}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_relative_links_resolve(doc: Path) -> None:
    targets = [m.group(1) for m in LINK.finditer(doc.read_text())]
    missing = [t for t in targets if "://" not in t and not (doc.parent / t).exists()]
    assert not missing, f"{doc.name}: links to missing files {missing}"
