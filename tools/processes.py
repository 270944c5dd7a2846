"""Child node processes that are always stopped by the code that started them.

``NodeProcess`` is a context manager: on exit (success, error or Ctrl-C) it sends SIGTERM to
the child it started, waits, and SIGKILLs it if it does not go; only that PID, never by name.
A parent that is itself SIGKILLed runs no cleanup at all, so the child is told the parent's PID
(``PNEUMOHIL_PARENT_PID``) and asks Linux to kill it when that parent dies
(:func:`dbc.nodecli.die_with_parent`, PR_SET_PDEATHSIG).  Linux sends that signal when the
*thread* that started the child ends, so start a node from a thread that outlives it (the
bench starts and stops its nodes in the thread that runs it).
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys

from dbc.nodecli import PARENT_ENV

__all__ = ["NodeProcess", "node_command"]

log = logging.getLogger(__name__)


def node_command(module: str, *args: str) -> list[str]:
    """``python -m <module> args...`` with this interpreter."""
    return [sys.executable, "-m", module, *map(str, args)]


class NodeProcess:
    def __init__(self, argv: list[str], name: str = "", stop_timeout: float = 5.0, env=None,
                 capture: bool = True):
        self.argv = argv
        self.name = name or os.path.basename(argv[2] if len(argv) > 2 else argv[0])
        self.stop_timeout = stop_timeout
        self.env = env
        self.capture = capture
        self.proc: subprocess.Popen | None = None
        self.stdout = ""
        self.stderr = ""

    def start(self) -> "NodeProcess":
        out = subprocess.PIPE if self.capture else None
        env = dict(os.environ if self.env is None else self.env)
        env[PARENT_ENV] = str(os.getpid())
        self.proc = subprocess.Popen(self.argv, stdout=out, stderr=out, text=True, env=env)
        log.info("started %s (pid %d)", self.name, self.proc.pid)
        return self

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait(self, timeout: float) -> int:
        """Wait for the child to end by itself; on timeout stop it and raise TimeoutError."""
        try:
            self._communicate(timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise TimeoutError(f"{self.name} (pid {self.pid}) did not finish within {timeout:g} s") from None
        return self.proc.returncode

    def _communicate(self, timeout: float) -> None:
        if self.capture:
            o, e = self.proc.communicate(timeout=timeout)
            self.stdout += o or ""
            self.stderr += e or ""
        else:
            self.proc.wait(timeout=timeout)

    def stop(self) -> int | None:
        """SIGTERM, wait, then SIGKILL; safe to call twice."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGTERM)
                self._communicate(self.stop_timeout)
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored SIGTERM; killing it", self.name, self.pid)
                self.proc.kill()
                self._communicate(self.stop_timeout)
            except ProcessLookupError:  # pragma: no cover - already gone
                pass
        elif self.capture and self.proc.stdout is not None and not self.proc.stdout.closed:
            self._communicate(self.stop_timeout)
        return self.proc.returncode

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
