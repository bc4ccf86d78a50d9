"""Write pipelines/merge.yaml from the stage configurations' defaults and descriptions.

Usage: .venv/bin/python tools/gen_merge_config.py [--check]
``--check`` fails when the file differs from what the code would write (run in the tests).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from gmld_logs.stages.merge_config import MergeConfig

PATH = Path(__file__).resolve().parents[1] / "pipelines" / "merge.yaml"
HEADER = [
    "# `gmld merge LOG... -o OUT --config pipelines/merge.yaml`: every stage's options, with their",
    "# defaults (written by tools/gen_merge_config.py). A section or key left out keeps its",
    "# default; flags given on the command line win.",
    "merge:",
]


def render() -> str:
    """The YAML text of the defaults, one commented line per option."""
    cfg = MergeConfig()
    lines = list(HEADER)
    for name in MergeConfig.model_fields:
        section = getattr(cfg, name)
        values = json.loads(section.model_dump_json())
        lines.append(f"  {name}:")
        for key, field in type(section).model_fields.items():
            text = yaml.safe_dump(values[key], default_flow_style=True).strip()
            text = text.removesuffix("...").strip()
            doc = " ".join((field.description or "").split())
            lines.append(f"    {key}: {text}" + (f"  # {doc}" if doc else ""))
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = render()
    if args.check:
        if not PATH.is_file() or PATH.read_text() != text:
            sys.exit(f"{PATH} is out of date: run tools/gen_merge_config.py")
        return
    PATH.write_text(text)


if __name__ == "__main__":
    main()
