"""Provenance of a run: the git revision of the code that ran it, for the run metadata.

The revision is read from the ``.git`` directory's files instead of running ``git``:
no subprocess at the start of a run, and no dependency on a git executable on a
robot's computer. A checkout whose ``.git`` is not a directory (a worktree, a
submodule) or no checkout at all reads as ``"unknown"``.
"""

from __future__ import annotations

from pathlib import Path


def git_revision(start: Path) -> str:
    """The checkout's HEAD commit, or "unknown" (no git call: reads .git directly)."""
    for d in (start, *start.parents):
        git = d / ".git"
        if git.is_dir():
            try:
                head = (git / "HEAD").read_text().strip()
                if head.startswith("ref: "):
                    ref = head[5:]
                    ref_file = git / ref
                    if ref_file.exists():
                        return ref_file.read_text().strip()
                    packed = git / "packed-refs"
                    if packed.exists():
                        for line in packed.read_text().splitlines():
                            if line.endswith(" " + ref):
                                return line.split()[0]
                    return "unknown"
                return head
            except OSError:
                return "unknown"
    return "unknown"
