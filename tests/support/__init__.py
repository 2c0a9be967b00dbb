"""Helpers shared by the tests: problem builders, network helpers, protocol peers."""

from pathlib import Path

#: the repository's root folder (tests run from a checkout)
REPO_ROOT = Path(__file__).resolve().parents[2]
