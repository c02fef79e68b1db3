"""``jamesd-ctl``: hold/resume/stop/status against the real daemon (the result checked in its state stream), a
daemon that does not obey, no daemon, usage errors; the Zenoh endpoints in the daemon's start-up line."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from jamesd.messages import StateEncoder
from jamesd_client import ctl
from tests.e2e_helpers import start_daemon
from tests.zenoh_helpers import endpoint, free_port


def jamesd_ctl(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "jamesd_client.ctl", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_hold_resume_status_and_stop_on_the_running_daemon() -> None:
    d = start_daemon()
    try:
        ep = ("--connect", d.endpoint)
        r = jamesd_ctl("status", *ep)
        assert r.returncode == 0, r.stderr
        lines = dict(ln.split(":", 1) for ln in r.stdout.splitlines())
        assert [k for k in lines][:5] == ["mode", "held", "target", "error", "faults"]
        assert lines["mode"].strip() == "active" and lines["held"].strip() == "no"
        assert lines["faults"].strip() == "none"
        r = jamesd_ctl("hold", *ep)
        assert r.returncode == 0 and "held = true" in r.stdout, r.stderr
        assert d.client.wait_state(lambda s: s["held"] is True, 2.0) is not None
        r = jamesd_ctl("status", "--json", *ep)
        assert r.returncode == 0 and json.loads(r.stdout)["held"] is True
        r = jamesd_ctl("resume", *ep)
        assert r.returncode == 0 and "held = false" in r.stdout, r.stderr
        r = jamesd_ctl("stop", *ep)
        assert r.returncode == 0 and "exited" in r.stdout, r.stderr
        assert d.wait_exit(10.0) == 0
        r = jamesd_ctl("status", *ep, "--timeout", "1")
        assert r.returncode == 1 and "no jamesd" in r.stderr
        # the start-up line names the endpoint clients connect to
        _, err = d.proc.communicate(timeout=10)
        assert f"Zenoh listening on {d.endpoint}" in err
    finally:
        d.close()


class FakeDaemon:
    """A Zenoh peer that publishes valid 'active, not held' states and subscribes to targets and commands, but
    never obeys a command."""

    def __init__(self) -> None:
        self.endpoint = endpoint(free_port())
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(cfg)
        self.subs = [self.session.declare_subscriber(f"james/arm/{k}", lambda s: None) for k in ("target", "command")]
        self.pub = self.session.declare_publisher("james/arm/state")
        self.enc = StateEncoder(4)
        self.enc.msg["mode"] = "active"
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            self.enc.msg["t"] += 0.02
            self.pub.put(self.enc.pack())
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.session.close()


@pytest.fixture
def fake() -> FakeDaemon:
    f = FakeDaemon()
    yield f
    f.close()


def test_a_command_that_is_not_obeyed_exits_1(fake: FakeDaemon) -> None:
    assert ctl.main(["status", "--connect", fake.endpoint]) == 0
    r = jamesd_ctl("hold", "--connect", fake.endpoint, "--timeout", "1.5")
    assert r.returncode == 1 and "not obeyed: held is not true after 1.5 s" in r.stderr
    r = jamesd_ctl("stop", "--connect", fake.endpoint, "--timeout", "0.5")
    assert r.returncode == 1 and "still there" in r.stderr


def test_no_daemon_exits_1_naming_where_it_looked(capsys: pytest.CaptureFixture[str]) -> None:
    ep = endpoint(free_port())
    assert ctl.main(["hold", "--connect", ep, "--timeout", "0.5"]) == 1
    assert f"no jamesd on james/arm/state via {ep}" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["bogus"], [], ["hold", "--json"], ["status", "--timeout", "0"]])
def test_usage_errors_exit_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as ei:
        ctl.main(argv)
    assert ei.value.code == 2


def test_status_text_names_target_error_and_faults() -> None:
    st = StateEncoder(4).msg
    st.update(mode="fault", held=True, target=[0.25, 0.1, -0.2], target_seq=7, err=0.0123,
              faults=["board 12: no feedback for 18 ms"])
    text = ctl.status_text(st)
    assert "mode:    fault" in text and "held:    yes" in text
    assert "target:  (+0.250, +0.100, -0.200) m (seq 7)" in text and "error:   12.3 mm" in text
    assert "faults:  board 12: no feedback for 18 ms" in text


def test_jamesd_target_exits_0_only_when_the_daemon_follows_its_target() -> None:
    """jamesd-target against the real daemon: followed (its seq echoed) → 0; held → 1 and why; no daemon → 1."""
    d = start_daemon()
    try:
        st = d.client.latest_state(5.0)
        assert st is not None and st["x"] is not None
        p = [str(round(v + dv, 3)) for v, dv in zip(st["x"], (0.02, 0.0, 0.01), strict=True)]
        r = subprocess.run([sys.executable, "-m", "jamesd_client.target_cli", *p, "--connect", d.endpoint],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "followed by jamesd" in r.stdout, r.stderr
        assert jamesd_ctl("hold", "--connect", d.endpoint).returncode == 0
        r = subprocess.run([sys.executable, "-m", "jamesd_client.target_cli", *p, "--connect", d.endpoint,
                            "--wait", "2"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "held" in r.stderr, (r.stdout, r.stderr)
    finally:
        d.close()
    r = subprocess.run([sys.executable, "-m", "jamesd_client.target_cli", "0.2", "-0.2", "-0.1", "--connect",
                        endpoint(free_port()), "--wait", "0.3"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no jamesd subscriber" in r.stderr
