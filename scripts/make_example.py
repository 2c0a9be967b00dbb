"""Regenerate the bundled example session ``lfh_casadi/data/example.lfhs``."""

from __future__ import annotations

import argparse
from pathlib import Path

from lfh_casadi.scripted.synthetic import make_session
from lfh_casadi.session import model as session_mod


def main() -> None:
    """Write the seeded example session."""
    ap = argparse.ArgumentParser(description=__doc__)
    default = Path(__file__).resolve().parents[1] / "lfh_casadi" / "data" / "example.lfhs"
    ap.add_argument("--out", type=Path, default=default)
    ap.add_argument("--samples", type=int, default=600)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    s, theta_star = make_session(args.samples, seed=args.seed)
    session_mod.save(s, args.out)
    print(f"wrote {args.out}: {s.n} samples, {s.annotations.m} edits; hidden theta*:\n{theta_star}")


if __name__ == "__main__":
    main()
