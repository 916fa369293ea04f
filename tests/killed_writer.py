"""A real writer process killed with SIGKILL in the middle of a write.

The child runs `script` (Python source, with the project importable), which starts a write
with the project's own writers, prints one line (what it is writing: a temporary's path) once
the write is under way, and then waits on its stdin, which the parent never closes: so the
kill always lands mid-write, without racing a timer.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class Writer:
    """A child writing until `kill()` (or the end of the `with` block) stops it."""

    def __init__(self, script: str, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.process = subprocess.Popen(
            [sys.executable, "-c", script, *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=env,
        )
        assert self.process.stdout is not None
        self.line = self.process.stdout.readline().strip()  # "" if it died before writing
        assert self.line, f"the writer ended before its write began ({self.process.wait()})"

    @property
    def pid(self) -> int:
        return self.process.pid

    def kill(self) -> None:
        """SIGKILL, as the OOM killer or a power cut would: no handler, no cleanup runs."""
        if self.process.poll() is None:
            self.process.kill()
        assert self.process.wait() == -signal.SIGKILL
        for pipe in (self.process.stdin, self.process.stdout):
            if pipe is not None:
                pipe.close()

    def __enter__(self) -> Writer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


def killed_mid_write(script: str, *args: str) -> tuple[int, str]:
    """Run `script` until its write is under way, SIGKILL it; its pid and printed line."""
    with Writer(script, *args) as writer:
        pass
    return writer.pid, writer.line


# Any file through hal.atomic_file (what session.json, trial.json, model files and --json
# outputs are written with), stopped after part of the new content is written.
ATOMIC_WRITE = """
import sys
from pathlib import Path
from hal.atomic_file import replaced_atomically
with replaced_atomically(Path(sys.argv[1])) as temporary:
    temporary.write_text("the first half of a new")
    print(temporary, flush=True)
    sys.stdin.read()
"""
