import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
for p in (REPO_ROOT / "motion_sources", REPO_ROOT / "tests" / "python"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))
