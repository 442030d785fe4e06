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


def test_the_controllers_own_xdist_workers_are_not_leftovers_but_their_children_are():
    """Under pytest-xdist the controller checks before xdist shuts its workers down: a child
    running execnet's bootstrap is its worker (not counted); another child, or a process a
    worker started, still is."""
    mark = uuid.uuid4().hex
    env = dict(os.environ, **{leftovers.MARKER: mark})
    worker = subprocess.Popen([sys.executable, "-c", "import sys;exec(eval(sys.stdin.readline()))"], env=env,
                              stdin=subprocess.PIPE, text=True)
    # the "worker" starts a process of its own, as a test in it would
    worker.stdin.write(repr("import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', "
                            "'import time; time.sleep(60)']); time.sleep(60)") + "\n")
    worker.stdin.flush()
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], env=env)
    try:
        deadline = time.monotonic() + 20
        while len(leftovers.left_running(mark, leftovers.ancestors())) < 3:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert worker.pid in leftovers._xdist_workers() and other.pid not in leftovers._xdist_workers()
        left = dict(leftovers.left_running(mark, leftovers.ancestors() | leftovers._xdist_workers()))
        assert other.pid in left and worker.pid not in left and len(left) == 2, left  # other + the worker's child
    finally:
        for pid in [p for p, _ in leftovers.left_running(mark, leftovers.ancestors())]:
            os.kill(pid, 9)
        worker.wait(10)
        other.wait(10)
