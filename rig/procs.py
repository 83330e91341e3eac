"""Child processes of a run: start, watch, stop, and never leave orphans.

Each node runs as its own OS process (``python -m rig.cli <subcommand>``)
in its own session, so a Ctrl-C at the terminal reaches only the rig, which
then stops the nodes in order with SIGTERM (they flush their logs and
summaries) and, after a grace period, SIGKILL.  ``NodeSet`` is a context
manager: whatever happens inside the ``with`` block, every child is stopped
on the way out.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Node:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    started: float = 0.0
    _log: object = field(default=None, repr=False)

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


def press_argv(*args: str) -> list[str]:
    """argv that runs ``press ARGS`` with this interpreter (works inside .venv
    without relying on PATH)."""
    return [sys.executable, "-m", "rig.cli", *args]


class NodeSet:
    def __init__(self, run_dir: Path, env: dict[str, str] | None = None):
        self.run_dir = run_dir
        self.nodes: list[Node] = []
        self.env = {**os.environ, **(env or {})}
        self.env.setdefault("PYTHONUNBUFFERED", "1")

    def start(self, name: str, argv: list[str]) -> Node:
        log_path = self.run_dir / f"{name}.stderr.log"
        fh = open(log_path, "wb")
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=self.env,
            start_new_session=True,
        )
        node = Node(name, argv, log_path, proc, time.monotonic(), fh)
        self.nodes.append(node)
        return node

    def dead(self, ignore: tuple[str, ...] = ()) -> list[Node]:
        """Nodes that have exited (any status), except those named in ignore."""
        return [n for n in self.nodes if n.name not in ignore and not n.alive()]

    def stop(self, node: Node, grace_s: float = 5.0) -> int | None:
        if node.proc is None:
            return None
        if node.alive():
            try:
                os.killpg(node.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                node.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(node.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                node.proc.wait(5.0)
        if node._log is not None:
            node._log.close()
            node._log = None
        return node.proc.returncode

    def wait(self, node: Node, timeout_s: float) -> int | None:
        try:
            return node.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop_all(self, grace_s: float = 5.0) -> dict[str, int | None]:
        # Stop in reverse start order: the consumers before the hub they use.
        return {n.name: self.stop(n, grace_s) for n in reversed(self.nodes)}

    def __enter__(self) -> "NodeSet":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
