"""Run the paper study (data/examples/paper.toml) and record its claims table for the README: what `make paper` runs.

Every experiment of the paper (Figures 2-4) runs as one `midle pipeline` on the store, ending in
a `paper` artifact (claims.json, paper.md with each report's figures). Its claims.json is copied to
claims/recorded/paper.json, and the README's paper table is rewritten from it (as
`make readme-tables` does for every table).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from readme_tables import README, fill, tables  # noqa: E402
from record import RECORDED  # noqa: E402

from midle_cli import pipeline  # noqa: E402
from midle_cli.artifacts import Store, paper_io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "data" / "examples" / "paper.toml"
RECORDING = RECORDED / "paper.json"


def main() -> None:
    """Run the study (steps already made are up to date), record its claims, rewrite the README's tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, default=Path("data/store"), help="store to run in [default: data/store]")
    parser.add_argument("--workers", type=int, default=2, help="processes a chain's teach steps run side by side in [default: 2]")
    args = parser.parse_args()
    result = pipeline.run(pipeline.load(STUDY), Store(args.store), backend=pipeline.Backend(workers=args.workers))
    print(result.text())
    if result.error is not None:
        raise SystemExit(f"paper.py: {result.error}")
    if result.paper is None:
        raise SystemExit(f"paper.py: the study {STUDY} made no paper artifact; fix: keep `paper = true` in its [study] table")
    shutil.copyfile(Path(result.paper).parent / paper_io.CLAIMS, RECORDING)
    README.write_text(fill(README.read_text(), tables()))
    print(f"the paper's claims: {result.paper}; recorded in {RECORDING.relative_to(ROOT)}, README.md tables rewritten")


if __name__ == "__main__":
    main()
