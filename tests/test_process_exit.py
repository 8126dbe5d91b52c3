"""A bus process ends whatever its way out: an exception that skips closing its Zenoh session, a
log that cannot be written. Otherwise its liveliness token would stay, and others would trust it."""

import subprocess
import sys

import pytest

from swarm_common.cli import LossyStream

pytestmark = pytest.mark.slow  # processes: `make test-fast` skips them

UNCLOSED = """
import zenoh
from swarm_common.bus import on_zenoh_thread, watch_liveliness
session = zenoh.open(zenoh.Config())
watch_liveliness(session, "t/alive/**", lambda sample: None, history=True)
session.declare_subscriber("t/data/**", on_zenoh_thread(lambda sample: None))
token = session.liveliness().declare_token("t/alive/me")
raise SystemExit(3)  # the way out of a crash: the session is never closed
"""


def test_a_process_that_never_closes_its_session_still_exits(env_with_repo):
    done = subprocess.run([sys.executable, "-c", UNCLOSED], env=env_with_repo, capture_output=True, timeout=60)
    assert done.returncode == 3, done.stderr.decode()[-2000:]


def test_an_agent_whose_log_cannot_be_written_keeps_running(env_with_repo, tmp_path):
    (tmp_path / "w.toml").write_text('name = "w"\n')
    with open("/dev/full", "w") as full:  # every write fails: No space left on device
        agent = subprocess.Popen([sys.executable, "-m", "orchestrator.cli", "agent", "--drone", "cf1", "--scenario",
                                  str(tmp_path / "w.toml"), "--lockstep"], env=env_with_repo, stdout=full,
                                 stderr=full)
    try:
        with pytest.raises(subprocess.TimeoutExpired):  # it waits for its run's start, as it should
            agent.wait(8.0)
    finally:
        agent.terminate()
        try:
            agent.wait(20.0)
        finally:
            if agent.poll() is None:  # (an agent that hangs on its way out must not outlive the test)
                agent.kill()
                agent.wait()


class Broken:
    def write(self, text: str) -> int:
        raise OSError(28, "No space left on device")

    def flush(self) -> None:
        raise OSError(28, "No space left on device")


def test_a_lossy_stream_counts_what_it_lost_and_passes_the_rest_on():
    lossy = LossyStream(Broken())
    assert lossy.write("lost line\n") == len("lost line\n")
    lossy.flush()
    assert lossy.lost == 2
    import io
    kept = io.StringIO()
    ok = LossyStream(kept)
    print("kept", file=ok)
    assert kept.getvalue() == "kept\n" and ok.lost == 0
