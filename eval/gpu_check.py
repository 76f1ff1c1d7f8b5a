"""Superseded by tests/test_cuda.py (``python -m tests.test_cuda`` or pytest) and tools/gpu_session.sh;
kept as a shim for the old device scripts until they are removed.  ``python eval/gpu_check.py``."""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

if __name__ == "__main__":
    from tests.test_cuda import main

    sys.exit(main())
