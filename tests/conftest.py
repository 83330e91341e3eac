"""Test tiers.

- ``tests/<package>/``: the fast tier (``make test``).  No child processes:
  a test there that starts one fails (the guard below), so the tier stays
  fast and self-contained.
- ``tests/system/``: multi-process and long runs, marked ``slow`` by their
  folder (``make test-all`` runs both tiers).  A test elsewhere may opt in
  with ``@pytest.mark.slow`` when it must start a process.
- ``tests/vcan/``: needs a real vcan0 (``make test-vcan``), collected only
  when named.

Hypothesis profiles: ``dev`` (the default, ``make test``) runs a tenth of
each property test's examples (``tests.helpers.examples``, at least 20);
``ci`` (``make test-all``, CI: ``--hypothesis-profile=ci``) runs the full
count written in the test.
"""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path

import pytest
from hypothesis import settings

# A suite started in the background by a non-interactive shell (`make test-all &`,
# nohup) inherits SIGINT ignored, and an ignored signal stays ignored across
# exec: every node the tests start would ignore the Ctrl-C some tests press.
# A Python handler is reset to the default in an exec'd child, so this gives
# the children back the default.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

settings.register_profile("dev", max_examples=10)
settings.register_profile("ci", max_examples=100)
settings.load_profile("dev")

SYSTEM = Path(__file__).resolve().parent / "system"
VCAN = Path(__file__).resolve().parent / "vcan"         # real vcan0: processes too


def pytest_collection_modifyitems(config, items):
    for item in items:
        parents = Path(str(item.fspath)).resolve().parents
        if SYSTEM in parents or VCAN in parents:
            item.add_marker(pytest.mark.slow)


# matplotlib's font manager runs fontconfig's fc-list once, when it builds its
# font cache on a fresh machine: a library's helper, not a node
_ALLOWED_TOOLS = {"fc-list"}


def _allowed(args) -> bool:
    argv = [args] if isinstance(args, (str, bytes)) else list(args)
    return bool(argv) and Path(str(argv[0])).name in _ALLOWED_TOOLS


@pytest.fixture(autouse=True)
def _no_child_processes_in_the_fast_tier(request, monkeypatch):
    if request.node.get_closest_marker("slow") is not None:
        return
    real = subprocess.Popen._execute_child

    def refuse(self, args, *a, **kw):
        if _allowed(args):
            return real(self, args, *a, **kw)
        raise AssertionError(f"the fast tier starts no child process ({args!r}): "
                             "move the test to tests/system/ or mark it slow")

    monkeypatch.setattr(subprocess.Popen, "_execute_child", refuse)
