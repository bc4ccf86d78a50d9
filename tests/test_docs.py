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


PIPELINES = sorted((ROOT / "pipelines").rglob("*.yaml"))
TOOL_PATH = re.compile(r"\btools/([\w-]+\.py)")
CODE_SPAN = re.compile(r"`(gmld [^`]+)`")


@pytest.mark.parametrize("doc", DOCS + PIPELINES, ids=lambda p: p.name)
def test_named_tools_exist(doc: Path) -> None:
    missing = sorted(
        {n for n in TOOL_PATH.findall(doc.read_text()) if not (ROOT / "tools" / n).is_file()}
    )
    assert not missing, f"{doc.name}: names tools that do not exist {missing}"


def _commands_in(text: str) -> list[list[str]]:
    """The words of every ``gmld ...`` command in code spans and in code blocks."""
    found = [m.group(1).split() for m in CODE_SPAN.finditer(text)]
    block = False
    for line in text.splitlines():
        if line.startswith("```"):
            block = not block
        elif block and line.startswith("gmld "):
            found += [part.split() for part in line.split("&&") if part.strip().startswith("gmld ")]
    return found


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_named_gmld_commands_exist(doc: Path) -> None:
    import typer

    from gmld_logs.cli.main import app

    top = typer.main.get_command(app).commands  # type: ignore[attr-defined]
    wrong = []
    for words in _commands_in(doc.read_text()):
        command = top.get(words[1]) if len(words) > 1 else None
        subcommands = getattr(command, "commands", None)
        if command is None or (
            subcommands is not None
            and words[1] != "eval"  # gmld eval OUT is gmld eval merge OUT
            and (len(words) < 3 or words[2] not in subcommands)
        ):
            wrong.append(" ".join(words[:3]))
    assert not wrong, f"{doc.name}: names gmld commands that do not exist {wrong}"
