"""Write the shipped tool definition files: ``python -m vicra_sim.make_roms [OUT_DIR]``.

The output is byte-for-byte reproducible (no dates are stored).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocols.ndi import build_rom

from .tools import SHIPPED_TOOLS

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "configs" / "roms"


def write_roms(out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for definition, file_name in SHIPPED_TOOLS.values():
        path = out_dir / file_name
        path.write_bytes(build_rom(definition))
        written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vicra_sim.make_roms", description=__doc__)
    parser.add_argument("out_dir", nargs="?", type=Path, default=DEFAULT_OUT, help=f"default {DEFAULT_OUT}")
    args = parser.parse_args(argv)
    for path in write_roms(args.out_dir):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
