import os
import shutil
import signal
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest

from robots import get_robot
from tests import leftovers

# every process the suite starts inherits this mark (tests/leftovers.py)
SUITE_ID = os.environ.setdefault(leftovers.MARKER, uuid.uuid4().hex)
_LEFT: list[tuple[int, str]] = []


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session, exitstatus):
    """After every fixture is torn down: the processes the suite started that still run fail
    the run; they are listed (pytest_terminal_summary) and then killed."""
    if hasattr(session.config, "workerinput"):  # an xdist worker: its controller checks
        return
    _LEFT[:] = leftovers.wait_left_running(SUITE_ID)
    if _LEFT and session.exitstatus == 0:
        session.exitstatus = 1


#: the modules whose tests time a realtime loop, a server, a C servo thread or a browser page:
#: under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``) they run in one worker, one
#: after the other (the timed lane), so that two timed loops never compete for the machine's two
#: cores; the other tests (models, laws, kernels, offline runs and batches, the store, the
#: command line's offline runs, and the realtime tests that time nothing, :data:`UNTIMED`) run in
#: the other worker meanwhile, and the timed lane's worker takes the rest of them once it is
#: done. That is the load of ``scripts/with-cpu-load`` (one busy process beside the loop), under
#: which the suite passed. In ``PARTLY_REALTIME`` only the tests that run the realtime loop
#: (``realtime`` in their id or parameters) join the group.
REALTIME_MODULES = {"test_api", "test_dashboard", "test_hardening", "test_hd", "test_routes", "test_worker"}
PARTLY_REALTIME = {"test_batch", "test_cli"}
#: tests of those modules that start no realtime loop (a background precompile, an offline run or
#: batch on a server; an experiment ticked in the test's own process on an exact clock): CPU
#: only, like the batch tests of the other worker
NOT_REALTIME = ("test_serve_precompile_compiles_in_the_background", "test_a_killed_server_leaves_no_process_behind[precompile]",
                "test_a_killed_server_leaves_no_process_behind[batch]",
                "test_a_killed_server_leaves_no_process_behind[simulate]",
                "test_a_cancelled_batch_keeps_its_rows_and_stops_its_runs",
                "test_compiled_arm_tick_equals_the_python_tick_with_the_numpy_law",
                "test_compiled_tick_equals_the_python_tick",
                "test_an_operator_target_moves_a_single_arm_smoothly_and_holds_it")


#: tests of those modules that do run a realtime loop but time nothing (no deadline, latency,
#: rate or stall is asserted; each starts its own server): they run in the other lane, with
#: the loops they start pinned to the first CPU (see :func:`pytest_runtest_setup`), while the
#: timed lane's loops take the last one, so two loops never share a core
UNTIMED = ("test_a_fuzz_run_of_the_openapi_schema_finds_no_server_error",
           "test_every_json_route_answers_as_its_openapi_document_says",
           "test_sigterm_stops_running_experiments_and_closes_their_recordings",
           "test_a_server_killed_while_recording_leaves_a_readable_recording",
           "test_the_server_on_postgresql_runs_exports_and_recovers_after_a_kill",
           "test_a_killed_server_leaves_no_process_behind[realtime",
           "test_off_loopback_a_token_guards_every_route_the_websocket_cors_and_bodies",
           "test_a_bug_in_the_worker_is_a_500_with_its_traceback_and_bad_input_stays_a_422",
           "test_a_token_guards_every_route_but_health",
           "test_a_warm_up_longer_than_the_start_timeout_is_waited_for_and_reported",
           "test_walls_added_moved_and_removed_in_the_worker",
           "test_cli_omni_without_library_is_a_clear_error_and_sim_still_works",
           "test_a_realtime_batch_over_rest_waits_for_the_device_and_the_estop_stops_it",
           "test_realtime_run_stopped_with_ctrl_c_keeps_its_samples")
#: this machine's CPUs, as the suite started
CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _realtime(item) -> bool:
    module = item.module.__name__.rsplit(".", 1)[-1]
    if item.name.startswith(NOT_REALTIME + UNTIMED):
        return False
    if module in REALTIME_MODULES:
        return True
    params = getattr(getattr(item, "callspec", None), "params", {})
    return module in PARTLY_REALTIME and ("realtime" in item.name or "realtime" in repr(params))


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _realtime(item):
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """The CPUs a realtime worker started by this test may pin itself to (``TELETUNE_CPUS``,
    :mod:`server.realtime.cpus`; set before the test's fixtures, so that the servers they start
    inherit it): every CPU for the timed lane (its workers take the last), the first alone for
    the other lane."""
    if len(CPUS) > 1:
        os.environ["TELETUNE_CPUS"] = ",".join(map(str, CPUS if _realtime(item) else CPUS[:1]))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if hasattr(config, "workerinput"):
        return
    tr = terminalreporter
    tr.section("processes left running by the suite")
    tr.write_line(f"{len(_LEFT)} processes left running by the suite")
    for pid, cmd in _LEFT:
        tr.write_line(f"  {pid}: {cmd[:300]}")
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass

BUILTIN = ["omni", "omni_2d", "planar_rrr", "planar_nlink"]
#: the shipped arms (robots.arms, from example-robot-data: a test dependency)
ARMS = ["panda", "xarm7", "ur5", "so101"]
ALL = [*BUILTIN, "planar_rrr_urdf", "omni_urdf", *ARMS]


def make(name):
    # a 4-link arm under gravity exercises the gravity basis of the N-link model
    return get_robot(name, n=4, gravity=9.81) if name == "planar_nlink" else get_robot(name)


@pytest.fixture(params=ALL)
def robot(request):
    return make(request.param)


@pytest.fixture(params=BUILTIN)
def builtin(request):
    return make(request.param)


def random_states(robot, count, seed=0, margin=0.05):
    """Configurations inside the limits (a margin from them) and random rates, seeded."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.limits.q_min + margin, robot.limits.q_max - margin
    for _ in range(count):
        yield rng.uniform(lo, hi), rng.standard_normal(robot.n), rng.standard_normal(robot.n), rng.standard_normal(robot.n)


@pytest.fixture(scope="session")
def fake_lib(tmp_path_factory):
    """tests/data/fake_libhd.c built with gcc: a stand-in libHD (the Omni cannot be attached here)."""
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed to build the stand-in libHD (make test installs it)")
    out = tmp_path_factory.mktemp("hd") / "libHD.so"
    src = Path(__file__).parent / "data" / "fake_libhd.c"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-Wall", "-Werror", "-o", str(out), str(src), "-lpthread", "-lm"], check=True)
    return str(out)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pg_bin(name: str) -> str:
    found = shutil.which(name)
    if found:
        return found
    for cand in sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"), reverse=True):
        return str(cand)
    pytest.fail(f"PostgreSQL's {name} is not installed (make test installs Debian's postgresql)")


@pytest.fixture(scope="session")
def postgres_url():
    """A real PostgreSQL server of the tests' own: initdb and pg_ctl on a free loopback port,
    as an unprivileged user (postgres refuses to run as root), removed afterwards."""
    import os
    import tempfile
    import time

    # its own directory, not pytest's numbered basetemp: another pytest session started meanwhile
    # (a developer's second run) deletes all but the three newest basetemps, this server's data
    # directory with them, and pg_ctl then cannot stop it (seen: a postgres left running)
    base = Path(tempfile.mkdtemp(prefix="teletune-pg-"))
    data, sock = base / "data", base / "sock"
    sock.mkdir()
    prefix: list[str] = []
    if os.geteuid() == 0:  # run the server as the package's postgres user, or nobody
        import pwd

        user = "postgres"
        try:
            pwd.getpwnam(user)
        except KeyError:
            user = "nobody"
        os.chmod(base, 0o777)
        os.chmod(sock, 0o777)
        for p in base.parents:
            if str(p) in ("/", "/tmp"):
                break
            os.chmod(p, os.stat(p).st_mode | 0o711)
        prefix = ["runuser", "-u", user, "--"]
    port = free_port()
    subprocess.run([*prefix, _pg_bin("initdb"), "-D", str(data), "-U", "teletune", "-A", "trust", "--no-sync", "-E", "UTF8"],
                   check=True, capture_output=True)
    opts = f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c fsync=off"
    subprocess.run([*prefix, _pg_bin("pg_ctl"), "-D", str(data), "-o", opts, "-l", str(base / "log"), "-w", "start"],
                   check=True, capture_output=True)
    postmaster = int((data / "postmaster.pid").read_text().split()[0])
    try:
        url = f"postgresql://teletune@127.0.0.1:{port}/postgres"
        deadline = time.monotonic() + 30
        import sqlalchemy as sa

        from server.store import engine_for

        while True:
            try:
                with engine_for(url).connect() as c:
                    c.execute(sa.text("select 1"))
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        yield url
    finally:
        subprocess.run([*prefix, _pg_bin("pg_ctl"), "-D", str(data), "-m", "immediate", "stop"], capture_output=True)
        try:  # whatever pg_ctl managed, the server is gone before its files are (if that pid is still it)
            if str(data).encode() in Path(f"/proc/{postmaster}/cmdline").read_bytes():
                os.kill(postmaster, signal.SIGKILL)
        except OSError:
            pass
        shutil.rmtree(base, ignore_errors=True)
