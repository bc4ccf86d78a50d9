"""Write docs/tables.md from schemas/tables.yaml (``--check`` exits 1 when the file is stale).

Usage: .venv/bin/python tools/gen_table_docs.py [--check]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gmld_logs.tables import table_definitions, table_schema

DOC = Path(__file__).resolve().parents[1] / "docs" / "tables.md"


def render() -> str:
    """The Markdown page for every table."""
    defs = table_definitions()
    lines = [
        "# Work-directory tables",
        "",
        f"Generated from `schemas/tables.yaml` (schema version {defs['version']}) by "
        "`tools/gen_table_docs.py`; do not edit by hand.",
        "",
        "`gmld ingest LOG... -o WORK` writes one Parquet file per table and session:",
        "`WORK/<table>/<session>.parquet`. Transforms are row-major 4x4 (16 values) named",
        "`T_target_source`; information matrices are row-major 6x6 over",
        "`[tx, ty, tz, rx, ry, rz]` (rotation vector).",
        "",
    ]
    for name, table in defs["tables"].items():
        schema = table_schema(name)
        lines += [
            f"## {name}",
            "",
            table["description"],
            "",
            "| column | Arrow type | meaning |",
            "|---|---|---|",
        ]
        for column in table["columns"]:
            arrow = str(schema.field(column["name"]).type).replace("|", "\\|")
            arrow = arrow.replace("<item: ", "<").replace("fixed_size_list<", "fixed_size_list<")
            lines.append(f"| `{column['name']}` | `{arrow}` | {column['doc']} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = render()
    if args.check:
        ok = DOC.exists() and DOC.read_text() == text
        print("docs/tables.md is up to date" if ok else "docs/tables.md is stale: regenerate it")
        return 0 if ok else 1
    DOC.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
