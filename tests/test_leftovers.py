"""The suite's own check for processes it leaves behind (tests/leftovers.py, run by conftest at
the end of every session): it finds an orphan whatever its parent, and does not count zombies."""

import os
import subprocess
import sys
import time
import uuid

from tests import leftovers

ORPHAN = """
import os, sys, time
if os.fork():
    os._exit(0)          # the parent leaves at once: the child is adopted (by PID 1 or a subreaper)
print(os.getpid(), flush=True)
time.sleep(60)
"""


def test_an_orphan_that_carries_the_mark_is_found_and_a_zombie_is_not():
    mark = uuid.uuid4().hex
    env = dict(os.environ, **{leftovers.MARKER: mark})
    p = subprocess.Popen([sys.executable, "-c", ORPHAN], env=env, stdout=subprocess.PIPE, text=True)
    orphan = int(p.stdout.readline())
    p.wait(10)
    try:
        found = dict(leftovers.left_running(mark, leftovers.ancestors()))
        assert list(found) == [orphan] and "time.sleep(60)" in found[orphan]
        assert leftovers.left_running(uuid.uuid4().hex) == []  # another mark: none
    finally:
        os.kill(orphan, 9)
    # a child that has exited but is not reaped yet (a zombie) holds nothing: not counted
    z = subprocess.Popen([sys.executable, "-c", "pass"], env=env)
    deadline = time.monotonic() + 10
    while open(f"/proc/{z.pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    deadline = time.monotonic() + 10
    while leftovers.left_running(mark, leftovers.ancestors()):  # the killed orphan, until it is gone
        assert time.monotonic() < deadline, leftovers.left_running(mark)
        time.sleep(0.05)
    z.wait()


def test_this_session_is_marked():
    """conftest marks the session, so every process a test starts inherits the mark."""
    assert os.environ.get(leftovers.MARKER)
    out = subprocess.run([sys.executable, "-c", f"import os; print(os.environ['{leftovers.MARKER}'])"],
                         capture_output=True, text=True, check=True).stdout.strip()
    assert out == os.environ[leftovers.MARKER]
