"""Run the paper study (data/examples/paper.toml) and record its claims table for the docs: what `make paper` runs.

Every experiment of the paper (Figures 2-4) runs as one `midle pipeline` on the store, ending in
a `paper` artifact (claims.json, paper.md with each report's figures). Its claims.json is copied to
claims/recorded/paper.json, and the generated tables that read it (docs/reproduction.md's claims
table, README.md's summary) are rewritten, as `make readme-tables` does for every table.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from readme_tables import write_all  # noqa: E402
from record import RECORDED  # noqa: E402

from midle_cli import pipeline  # noqa: E402
from midle_cli.artifacts import Store, paper_io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "data" / "examples" / "paper.toml"
RECORDING = RECORDED / "paper.json"


def main() -> None:
    """Run the study (steps already made are up to date), record its claims, rewrite the documents' tables."""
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
    changed = write_all()
    print(f"the paper's claims: {result.paper}; recorded in {RECORDING.relative_to(ROOT)}; tables rewritten in: {', '.join(changed) or 'none'}")


if __name__ == "__main__":
    main()
