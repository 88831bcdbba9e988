"""Process helpers shared by the tests that kill controllers and their recorder's writer process."""

from __future__ import annotations

from pathlib import Path


def gone(pid: int) -> bool:
    """True when pid no longer runs (exited, or a zombie waiting for its reaper)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return True
    return state in ("Z", "X")
