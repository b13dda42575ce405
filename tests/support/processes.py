"""Child processes of the end-to-end tests (`powersim`, `powersvc run` subprocesses)."""
from __future__ import annotations

import signal
import subprocess

__all__ = ["stop_process"]


def stop_process(proc: subprocess.Popen, sig=signal.SIGTERM, timeout_s: float = 10.0) -> int:
    """Signal a child process and wait for it (killed if it does not end within ``timeout_s``); its return code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode
