"""services.up on real processes: dependency order and healthchecks, replicas, CPU pinning, restarts,
Ctrl-C (dependents first, a second Ctrl-C kills) and the status file.

Each run launches ``python -m services.up`` on a small compose file in ``tmp_path`` whose commands
are tiny Python scripts, so they exercise processes, signals and restarts without the VILTA services.
Every wait is bounded; nothing asserts on timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from proto.cpus import usable_cpus
from tests.services.compose_files import started, write_compose

REPO = Path(__file__).resolve().parents[2]

# -- real runs -------------------------------------------------------------------------------------

LIMIT_S = 60


def script(directory: Path, name: str, body: str) -> str:
    (directory / name).write_text(textwrap.dedent(body))
    return name


def up(compose: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the launcher to its end (bounded), from the repository so ``services`` imports."""
    return subprocess.run(
        [sys.executable, "-m", "services.up", "-f", str(compose), *args],
        cwd=REPO,
        env={**os.environ, "NO_COLOR": "1", **(env or {})},
        capture_output=True,
        text=True,
        timeout=LIMIT_S,
    )


def interrupted(compose: Path, ready: Callable[[], object], *args: str) -> tuple[int, str]:
    """Run the launcher until ``ready()`` holds, then Ctrl-C it: its exit code and its output."""
    launcher = subprocess.Popen(
        [sys.executable, "-m", "services.up", "-f", str(compose), *args],
        cwd=REPO,
        env={**os.environ, "NO_COLOR": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        wait_for(ready, "the services to be up")
        launcher.send_signal(signal.SIGINT)
        output, _ = launcher.communicate(timeout=LIMIT_S)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    return launcher.returncode, output


def wait_for(predicate, what: str, limit_s: float = 30.0) -> None:
    deadline = time.monotonic() + limit_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting for a reaper counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def test_dependency_order_waits_for_healthcheck(tmp_path: Path) -> None:
    script(
        tmp_path,
        "slow.py",
        """\
        import pathlib, time
        time.sleep(0.5)
        pathlib.Path("ready").write_text("yes")
        with open("order.log", "a") as f:
            f.write("slow-ready\\n")
        time.sleep(600)
        """,
    )
    script(
        tmp_path,
        "after.py",
        """\
        import os, pathlib, sys
        with open("order.log", "a") as f:
            f.write(f"after ready={pathlib.Path('ready').exists()} url={os.environ['URL']}\\n")
        """,
    )
    compose = write_compose(
        tmp_path,
        {
            "slow": {
                "command": ["python", "slow.py"],
                "healthcheck": {
                    "test": ["CMD", "python", "-c", "import os, sys; sys.exit(not os.path.exists('ready'))"],
                    "interval": "200ms",
                    "timeout": "10s",
                    "retries": 100,
                },
            },
            "after": {
                "command": ["python", "after.py"],
                "environment": {"URL": "http://slow:${SLOW_PORT:-1234}/readyz"},
                "depends_on": {"slow": {"condition": "service_healthy"}},
            },
        },
    )
    result = up(compose, "--exit-code-from", "after")
    assert result.returncode == 0, result.stdout + result.stderr
    lines = (tmp_path / "order.log").read_text().splitlines()
    assert lines == ["slow-ready", "after ready=True url=http://127.0.0.1:1234/readyz"]
    assert "slow is healthy" in result.stdout


def test_replicas_get_an_index(tmp_path: Path) -> None:
    script(
        tmp_path,
        "worker.py",
        """\
        import os, sys
        print(f"replica={os.environ['VILTA_REPLICA']}", flush=True)
        sys.exit(3)
        """,
    )
    compose = write_compose(
        tmp_path, {"worker": {"command": ["python", "worker.py"], "deploy": {"replicas": 2}}}
    )
    result = up(compose, "--exit-code-from", "worker")
    assert result.returncode == 3, result.stdout + result.stderr
    assert "worker.1 | replica=1" in result.stdout
    assert "worker.2 | replica=2" in result.stdout


def test_a_cpuset_pins_the_process_and_the_threads_it_starts(tmp_path: Path) -> None:
    script(
        tmp_path,
        "report.py",
        """\
        import os, threading
        seen = {}
        worker = threading.Thread(target=lambda: seen.update(thread=sorted(os.sched_getaffinity(0))))
        worker.start(); worker.join()
        print(f"main={sorted(os.sched_getaffinity(0))} thread={seen['thread']}", flush=True)
        """,
    )
    last = usable_cpus()[-1]
    compose = write_compose(
        tmp_path,
        {
            "pinned": {"command": ["python", "report.py"], "cpuset": "${PINNED:-}"},
            "free": {
                "command": ["python", "report.py"],
                "cpuset": "${FREE:-}",
                "depends_on": started("pinned"),
            },
        },
    )
    result = up(compose, "--exit-code-from", "free", env={"PINNED": str(last)})
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"pinned | main=[{last}] thread=[{last}]" in result.stdout
    assert f"free   | main={usable_cpus()} thread={usable_cpus()}" in result.stdout


def test_an_unhealthy_dependency_stops_the_run(tmp_path: Path) -> None:
    script(tmp_path, "after.py", "open('after.ran', 'w').write('no')\n")
    compose = write_compose(
        tmp_path,
        {
            "sick": {
                "command": ["python", "-c", "import time; time.sleep(600)"],
                "healthcheck": {
                    "test": ["CMD", "python", "-c", "raise SystemExit(1)"],
                    "interval": "100ms",
                    "retries": 2,
                },
            },
            "after": {
                "command": ["python", "after.py"],
                "depends_on": {"sick": {"condition": "service_healthy"}},
            },
        },
    )
    result = up(compose)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "sick is unhealthy after 2 failed checks" in result.stdout
    assert "dependency failed: sick is unhealthy" in result.stdout
    assert not (tmp_path / "after.ran").exists()


def test_crashing_service_is_restarted(tmp_path: Path) -> None:
    script(
        tmp_path,
        "crash.py",
        """\
        import pathlib, sys, time
        counter = pathlib.Path("count")
        n = int(counter.read_text()) + 1 if counter.exists() else 1
        counter.write_text(str(n))
        print(f"run {n}", flush=True)
        if n < 3:
            sys.exit(1)
        time.sleep(600)
        """,
    )
    script(
        tmp_path,
        "watch.py",
        """\
        import pathlib, time
        while not (pathlib.Path("count").exists() and pathlib.Path("count").read_text() == "3"):
            time.sleep(0.05)
        raise SystemExit(7)
        """,
    )
    compose = write_compose(
        tmp_path,
        {
            "crash": {"command": ["python", "crash.py"], "restart": "on-failure"},
            "watch": {"command": ["python", "watch.py"], "depends_on": started("crash")},
        },
    )
    result = up(compose, "--exit-code-from", "watch")
    assert result.returncode == 7, result.stdout + result.stderr
    assert (tmp_path / "count").read_text() == "3"
    assert "restarting crash in" in result.stdout and "(restart 2)" in result.stdout
    assert "(restart 3)" not in result.stdout


def test_no_restart_policy_means_no_restart(tmp_path: Path) -> None:
    compose = write_compose(
        tmp_path,
        {
            "once": {
                "command": ["python", "-c", "print('ran', flush=True); raise SystemExit(5)"],
                "restart": "no",
            }
        },
    )
    result = up(compose)
    assert result.returncode == 0
    assert result.stdout.count("once | ran") == 1
    assert "restarting" not in result.stdout


def test_config_errors_start_nothing(tmp_path: Path) -> None:
    script(tmp_path, "a.py", "open('a.ran', 'w').write('no')\n")
    compose = write_compose(
        tmp_path,
        {
            "a": {"command": ["python", "a.py"]},
            "b": {"command": ["true"], "depends_on": started("c")},
            "c": {"command": ["true"], "depends_on": started("b")},
        },
    )
    result = up(compose)
    assert result.returncode == 2
    assert "dependency cycle" in result.stderr
    assert not (tmp_path / "a.ran").exists()
    missing = up(tmp_path / "absent.yml")
    assert missing.returncode == 2 and "compose file not found" in missing.stderr


def test_sigint_stops_every_process_and_leaves_no_orphans(tmp_path: Path) -> None:
    script(
        tmp_path,
        "sleeper.py",
        """\
        import os, pathlib, signal, subprocess, sys, time
        if os.environ.get("STUBBORN"):
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # only SIGKILL after the grace period stops it
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        name = f"{os.environ['NAME']}-{os.environ['VILTA_REPLICA']}"
        pathlib.Path("pids").mkdir(exist_ok=True)
        pathlib.Path(f"pids/{name}.tmp").write_text(f"{os.getpid()} {child.pid}")
        os.replace(f"pids/{name}.tmp", f"pids/{name}")
        time.sleep(600)
        """,
    )
    compose = write_compose(
        tmp_path,
        {
            "polite": {
                "command": ["python", "sleeper.py"],
                "environment": {"NAME": "polite"},
                "deploy": {"replicas": 2},
            },
            "stubborn": {
                "command": ["python", "sleeper.py"],
                "environment": {"NAME": "stubborn", "STUBBORN": "1"},
                "restart": "on-failure",
            },
        },
    )
    pid_dir, pids = tmp_path / "pids", []

    def three_running() -> bool:
        if not (pid_dir.is_dir() and len(list(pid_dir.glob("*-[0-9]"))) == 3):
            return False
        pids[:] = [int(p) for f in pid_dir.glob("*-[0-9]") for p in f.read_text().split()]
        return all(alive(pid) for pid in pids)  # every process and its child, before the Ctrl-C

    code, output = interrupted(compose, three_running, "--timeout", "1")
    assert len(pids) == 6, pids
    assert code == 128 + signal.SIGINT, output
    assert "stopping on SIGINT" in output
    assert "stubborn | did not stop in time: SIGKILL" in output
    assert "restarting" not in output  # a stop is not a crash
    wait_for(lambda: not any(alive(pid) for pid in pids), "every child and grandchild to be gone", 10.0)


@pytest.mark.parametrize("through_an_exited_service", [False, True])
def test_a_stop_goes_dependents_first_and_waits_for_them(
    tmp_path: Path, through_an_exited_service: bool
) -> None:
    """As compose stops: what depends on a service exits before that service gets its SIGTERM, so a
    learner stopping slowly still has its router (here: `top` takes 1 s and checks `base` lives),
    also where the dependency goes through a service that has already exited."""
    script(
        tmp_path,
        "stopper.py",
        """\
        import os, pathlib, signal, sys, time
        name, base = os.environ["NAME"], pathlib.Path("base.pid")
        def on_term(_signum, _frame):
            if name == "top":
                time.sleep(1.0)  # a slow stop: a checkpoint, a summary
                pid = int(base.read_text())
                os.kill(pid, 0)  # raises if base is already gone
                pathlib.Path("top.stopped").write_text(str(time.time()))
            else:
                pathlib.Path("base.stopped").write_text(str(time.time()))
            sys.exit(0)
        signal.signal(signal.SIGTERM, on_term)
        if name == "base":
            base.write_text(str(os.getpid()))
        pathlib.Path(f"{name}.ready").write_text("")
        time.sleep(600)
        """,
    )
    compose = write_compose(
        tmp_path,
        {
            "base": {"command": ["python", "stopper.py"], "environment": {"NAME": "base"}},
            "middle": {"command": ["true"], "depends_on": started("base")},
            "top": {
                "command": ["python", "stopper.py"],
                "environment": {"NAME": "top"},
                "depends_on": started("middle" if through_an_exited_service else "base"),
            },
        },
    )

    def both_ready() -> bool:
        return all((tmp_path / f"{n}.ready").exists() for n in ("base", "top"))

    code, output = interrupted(compose, both_ready, "--timeout", "5")
    assert code == 128 + signal.SIGINT and "SIGKILL" not in output, output
    top, base = (float((tmp_path / f"{n}.stopped").read_text()) for n in ("top", "base"))
    assert top < base, output  # base got its SIGTERM only after top had exited


def test_a_second_ctrl_c_kills_what_the_first_is_waiting_for(tmp_path: Path) -> None:
    script(
        tmp_path,
        "deaf.py",
        """\
        import pathlib, signal, time
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # waits out any grace period
        pathlib.Path("deaf.ready").write_text("")
        time.sleep(600)
        """,
    )
    compose = write_compose(tmp_path, {"deaf": {"command": ["python", "deaf.py"]}})
    status_path = tmp_path / "logs" / "status.json"

    def stopping() -> bool:
        return status_path.is_file() and json.loads(status_path.read_text())["state"] == "stopping"

    def stop_twice() -> bool:
        if (tmp_path / "deaf.ready").exists() and status_path.is_file():
            os.kill(launcher_pid(), signal.SIGINT)
            wait_for(stopping, "the first Ctrl-C to start the stop")
            return True
        return False

    def launcher_pid() -> int:
        return json.loads(status_path.read_text())["launcher_pid"]

    # A grace period longer than the test's bound: only the second Ctrl-C can end it in time.
    code, output = interrupted(
        compose, stop_twice, "--timeout", str(LIMIT_S * 2), "--log-dir", str(tmp_path / "logs")
    )
    assert code == 128 + signal.SIGINT, output
    assert "deaf | killed (a second Ctrl-C): SIGKILL" in output, output


def test_status_file_tracks_pids_restarts_and_the_end(tmp_path: Path) -> None:
    script(
        tmp_path,
        "flaky.py",
        """\
        import os, pathlib, sys, time
        counter = pathlib.Path("count")
        n = int(counter.read_text()) + 1 if counter.exists() else 1
        counter.write_text(str(n))
        pathlib.Path(f"pid-{n}.tmp").write_text(str(os.getpid()))
        os.replace(f"pid-{n}.tmp", f"pid-{n}")  # whole or absent: the test reads it as soon as it exists
        if n < 2:
            sys.exit(1)
        time.sleep(600)
        """,
    )
    compose = write_compose(
        tmp_path,
        {
            "flaky": {"command": ["python", "flaky.py"], "restart": "on-failure"},
            "other": {"command": ["python", "-c", "import time; time.sleep(600)"], "deploy": {"replicas": 2}},
        },
    )
    status_path = tmp_path / "logs" / "status.json"

    def status() -> dict:
        return json.loads(status_path.read_text()) if status_path.is_file() else {}

    def restarted() -> bool:
        flaky = status().get("replicas", {}).get("flaky", {})
        return flaky.get("restarts") == 1 and flaky.get("state") == "running"

    launcher = subprocess.Popen(
        [sys.executable, "-m", "services.up", "-f", str(compose), "--log-dir", str(tmp_path / "logs")],
        cwd=REPO,
        env={**os.environ, "NO_COLOR": "1"},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_for(restarted, "flaky restarted once, as the status file says")
        wait_for(lambda: (tmp_path / "pid-2").is_file(), "the second run to write its pid")
        now = status()
        assert now["launcher_pid"] == launcher.pid and now["state"] == "running"
        assert set(now["replicas"]) == {"flaky", "other.1", "other.2"}
        assert now["replicas"]["flaky"]["pid"] == int((tmp_path / "pid-2").read_text())
        assert now["replicas"]["other.2"]["service"] == "other" and now["replicas"]["other.2"]["replica"] == 2
        assert all(alive(r["pid"]) for r in now["replicas"].values())
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=LIMIT_S)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    end = status()
    assert end["state"] == "stopped" and end["result"] == 128 + signal.SIGTERM
    assert all(r["pid"] is None and r["state"] == "exited" for r in end["replicas"].values())
    assert end["replicas"]["flaky"]["restarts"] == 1


def test_no_status_file_when_asked_for_none(tmp_path: Path) -> None:
    compose = write_compose(tmp_path, {"once": {"command": ["python", "-c", "pass"]}})
    result = up(compose, "--log-dir", str(tmp_path / "logs"), "--status-file", "")
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "logs" / "once.log").is_file()
    assert not (tmp_path / "logs" / "status.json").exists()
