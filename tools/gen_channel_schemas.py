"""Generate ``schemas/channels/<pkg>__<Type>.msg``: the ros2msg schema text of each written channel.

Run ``python tools/gen_channel_schemas.py`` to (re)write the files, ``--check`` to exit 1 when a
file is missing or differs from what the typestore generates.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gmld_logs.io.channel_schemas import KNOWN_CHANNEL_TYPES, schema_filename
from gmld_logs.io.typestore import ros2_typestore

OUT_DIR = Path(__file__).resolve().parent.parent / "schemas" / "channels"


def generated() -> dict[str, str]:
    """File name -> schema text for every channel type."""
    store = ros2_typestore()
    return {
        schema_filename(t): store.generate_msgdef(t, ros_version=2)[0] for t in KNOWN_CHANNEL_TYPES
    }


def main(argv: list[str] | None = None) -> int:
    """Write the schema files, or with ``--check`` report the stale ones."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if any file differs")
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="output directory")
    args = parser.parse_args(argv)
    stale = []
    for name, text in generated().items():
        path = args.out / name
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current == text:
            continue
        if args.check:
            stale.append(name)
        else:
            args.out.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path}")
    if stale:
        print(
            f"stale channel schemas in {args.out}: {', '.join(stale)}; "
            "run python tools/gen_channel_schemas.py",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
