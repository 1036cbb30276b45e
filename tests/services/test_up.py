"""services.up: compose interpolation, .env files, dependency order, hostnames, refusals of what the
project's compose files do not use, and real local runs.

The real runs launch ``python -m services.up`` on small compose files in ``tmp_path`` whose commands
are tiny Python scripts, so they exercise processes, signals and restarts without the VILTA services.
Every wait is bounded; nothing asserts on timing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from proto.cpus import usable_cpus
from services import up as launcher

REPO = Path(__file__).resolve().parents[2]
ENV = {"SET": "value", "EMPTY": "", "PORT": "7447", "FALLBACK": "fb"}


# -- interpolation ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("${SET}", "value"),
        ("$SET", "value"),
        ("$SET/x", "value/x"),
        ("${UNSET}", ""),
        ("${SET:-d}", "value"),
        ("${EMPTY:-d}", "d"),
        ("${UNSET:-d}", "d"),
        ("${SET-d}", "value"),
        ("${EMPTY-d}", ""),
        ("${UNSET-d}", "d"),
        ("${SET:+alt}", "alt"),
        ("${EMPTY:+alt}", ""),
        ("${EMPTY+alt}", "alt"),
        ("${UNSET+alt}", ""),
        ("${SET:?boom}", "value"),
        ("${EMPTY?boom}", ""),
        ("${UNSET:-${FALLBACK}}", "fb"),
        ("${UNSET:-${ALSO_UNSET:-deep}}", "deep"),
        ("${UNSET:-a:b/c}", "a:b/c"),
        ("tcp/0.0.0.0:${PORT:-1}", "tcp/0.0.0.0:7447"),
        ("$$SET", "$SET"),
        ("$${SET}", "${SET}"),
        ("cost: 5$", "cost: 5$"),
        ("$1 and $-", "$1 and $-"),
        ("${UNSET:-}", ""),
    ],
)
def test_interpolation_cases(text: str, expected: str) -> None:
    assert launcher.interpolate(text, ENV) == expected


def test_unset_variables_are_reported() -> None:
    missing: set[str] = set()
    launcher.interpolate("${A} $B ${C:-c} ${SET}", ENV, missing)
    assert missing == {"A", "B"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("${UNSET:?set UNSET please}", "set UNSET please"),
        ("${EMPTY:?empty is not enough}", "empty is not enough"),
        ("${UNSET?}", "UNSET"),
        ("${SET", "unterminated"),
        ("${1BAD}", "invalid interpolation"),
        ("${}", "invalid interpolation"),
    ],
)
def test_interpolation_errors(text: str, message: str) -> None:
    with pytest.raises(launcher.ComposeError, match=message):
        launcher.interpolate(text, ENV)


@given(st.text().filter(lambda t: "$" not in t))
def test_text_without_dollar_passes_through(text: str) -> None:
    assert launcher.interpolate(text, ENV) == text


@given(st.text())
def test_escaped_text_comes_back_literally(text: str) -> None:
    assert launcher.interpolate(text.replace("$", "$$"), ENV) == text


@pytest.mark.parametrize(
    ("value", "seconds"), [("2s", 2.0), ("500ms", 0.5), ("1m30s", 90.0), (3, 3.0), ("1h", 3600.0)]
)
def test_durations(value: object, seconds: float) -> None:
    assert launcher.parse_duration(value, "x") == pytest.approx(seconds)


def test_bad_duration() -> None:
    with pytest.raises(launcher.ComposeError, match="invalid duration"):
        launcher.parse_duration("soon", "healthcheck.interval")


# -- .env files ------------------------------------------------------------------------------------


def test_env_file_syntax(tmp_path: Path) -> None:
    path = tmp_path / ".env"
    path.write_text(
        textwrap.dedent(
            """\
            # a comment

            PLAIN=plain value
            export EXPORTED=yes
            SINGLE='literal ${PLAIN} # kept'
            DOUBLE="line\\none ${PLAIN}"
            INLINE=value # comment
            HASH=a#b
            REF=${PLAIN}-ref
            FROM_SHELL=${SHELL_ONLY:-none}
            EMPTY=
            """
        )
    )
    values = launcher.parse_env_file(path, {"SHELL_ONLY": "shell"})
    assert values == {
        "PLAIN": "plain value",
        "EXPORTED": "yes",
        "SINGLE": "literal ${PLAIN} # kept",
        "DOUBLE": "line\none plain value",
        "INLINE": "value",
        "HASH": "a#b",
        "REF": "plain value-ref",
        "FROM_SHELL": "shell",
        "EMPTY": "",
    }


def test_env_file_bad_line(tmp_path: Path) -> None:
    path = tmp_path / ".env"
    path.write_text("GOOD=1\nnot a pair\n")
    with pytest.raises(launcher.ComposeError, match=r"\.env:2"):
        launcher.parse_env_file(path)


def write_compose(directory: Path, services: dict, **top: object) -> Path:
    path = directory / "docker-compose.yml"
    path.write_text(yaml.safe_dump({"services": services, **top}, sort_keys=False))
    return path


def started(*names: str) -> dict:
    """``depends_on`` waiting for ``names`` to be started."""
    return {name: {"condition": "service_started"} for name in names}


def test_env_file_feeds_interpolation_and_shell_wins(tmp_path: Path) -> None:
    (tmp_path / ".env").write_text("FROM_FILE=file\nBOTH=file\nACTORS=3\n")
    path = write_compose(
        tmp_path,
        {
            "a": {
                "command": ["python", "a.py"],
                "environment": {"X": "${FROM_FILE}", "Y": "${BOTH}", "Z": None, "W": None},
                "deploy": {"replicas": "${ACTORS:-1}"},
            }
        },
    )
    project = launcher.load_project(path, environ={"BOTH": "shell", "Z": "from-env"})
    service = project.services["a"]
    assert service.environment == {"X": "file", "Y": "shell", "Z": "from-env"}  # W: unset stays unset
    assert service.replicas == 3


def test_explicit_env_file_must_exist(tmp_path: Path) -> None:
    path = write_compose(tmp_path, {"a": {"command": ["true"]}})
    with pytest.raises(launcher.ComposeError, match="env file not found"):
        launcher.load_project(path, env_file=tmp_path / "nope.env", environ={})


def test_required_variable_fails_before_start(tmp_path: Path) -> None:
    path = write_compose(
        tmp_path, {"a": {"command": ["true"], "environment": {"K": "${KEY:?KEY is needed}"}}}
    )
    with pytest.raises(launcher.ComposeError, match="KEY is needed"):
        launcher.load_project(path, environ={})


# -- the model -------------------------------------------------------------------------------------


def test_command_forms_and_environment_values(tmp_path: Path) -> None:
    path = write_compose(
        tmp_path,
        {
            "a": {
                "command": "python a.py --x 'two words'",
                "environment": {"A": "x=y", "C": None, "D": None},
            },
            "b": {"command": ["python", "b.py"], "environment": {"N": 3, "T": True, "S": "s"}},
        },
    )
    project = launcher.load_project(path, environ={"C": "from-env"})
    assert project.services["a"].command == ["python", "a.py", "--x", "two words"]
    assert project.services["a"].environment == {"A": "x=y", "C": "from-env"}
    assert project.services["b"].environment == {"N": "3", "T": "true", "S": "s"}


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("tcp/router:7447", "tcp/127.0.0.1:7447"),
        ("tcp/router:7447,tcp/editor:7448", "tcp/127.0.0.1:7447,tcp/127.0.0.1:7448"),
        ("http://editor:8080/readyz", "http://127.0.0.1:8080/readyz"),
        ("http://editor", "http://127.0.0.1"),
        ("https://user:pw@editor:1/x", "https://user:pw@127.0.0.1:1/x"),
        ("router:7447", "127.0.0.1:7447"),
        ("router", "router"),  # ZENOH_MODE=router is a word, not a host
        ("runs/editor/edits.jsonl", "runs/editor/edits.jsonl"),
        ("http://editorial:8080", "http://editorial:8080"),
        ("http://my-editor:8080", "http://my-editor:8080"),
        ("tcp/routers:7447", "tcp/routers:7447"),
        ("tcp/10.0.0.5:7447", "tcp/10.0.0.5:7447"),
    ],
)
def test_hostname_mapping(value: str, expected: str) -> None:
    assert launcher.map_hostnames(value, ["router", "editor"]) == expected


def test_hostnames_are_mapped_in_environment(tmp_path: Path) -> None:
    path = write_compose(
        tmp_path,
        {
            "router": {"command": ["true"], "environment": {"ZENOH_MODE": "router"}},
            "actor": {"command": ["true"], "environment": {"ZENOH_CONNECT": "tcp/router:${PORT:-7447}"}},
        },
    )
    project = launcher.load_project(path, environ={"PORT": "9000"})
    assert project.services["actor"].environment["ZENOH_CONNECT"] == "tcp/127.0.0.1:9000"
    assert project.services["router"].environment["ZENOH_MODE"] == "router"


def test_dependency_order(tmp_path: Path) -> None:
    path = write_compose(
        tmp_path,
        {
            "actor": {
                "command": ["true"],
                "depends_on": {
                    "router": {"condition": "service_healthy"},
                    "learner": {"condition": "service_started"},
                    "init": {},
                },
            },
            "learner": {"command": ["true"], "depends_on": {"router": None}},
            "router": {"command": ["true"], "healthcheck": {"test": ["CMD", "true"]}},
            "init": {"command": ["true"]},
        },
    )
    project = launcher.load_project(path, environ={})
    order = project.order
    assert order.index("router") < order.index("learner") < order.index("actor")
    assert order.index("init") < order.index("actor")
    assert project.services["learner"].depends_on == {"router": "service_started"}
    assert project.services["actor"].depends_on["init"] == "service_started"
    assert launcher.select(project, ["learner"]) == ["router", "learner"]
    assert launcher.select(project, ["learner"], with_deps=False) == ["learner"]


@pytest.mark.parametrize(
    ("services", "message"),
    [
        (
            {
                "a": {"command": ["true"], "depends_on": started("b")},
                "b": {"command": ["true"], "depends_on": started("a")},
            },
            r"dependency cycle: (a -> b -> a|b -> a -> b)",
        ),
        (
            {
                "a": {"command": ["true"], "depends_on": started("c")},
                "b": {"command": ["true"], "depends_on": started("a")},
                "c": {"command": ["true"], "depends_on": started("b")},
            },
            "dependency cycle",
        ),
        ({"a": {"command": ["true"], "depends_on": started("a")}}, r"dependency cycle: a -> a"),
        ({"a": {"command": ["true"], "depends_on": started("ghost")}}, "unknown service 'ghost'"),
        ({"a": {"image": "x"}}, "service 'a': no 'command'"),
        (
            {
                "a": {"command": ["true"], "depends_on": {"b": {"condition": "service_healthy"}}},
                "b": {"command": ["true"]},
            },
            "has no healthcheck",
        ),
        (
            {
                "a": {"command": ["true"], "depends_on": {"b": {"condition": "soon"}}},
                "b": {"command": ["true"]},
            },
            "condition 'soon' is not supported",
        ),
        ({"a": {"command": ["true"], "restart": "sometimes"}}, "restart 'sometimes' is not supported"),
        ({"a": {"command": ["true"], "deploy": {"replicas": "many"}}}, "replicas must be an integer"),
    ],
)
def test_configuration_errors(tmp_path: Path, services: dict, message: str) -> None:
    with pytest.raises(launcher.ComposeError, match=message):
        launcher.load_project(write_compose(tmp_path, services), environ={})


@pytest.mark.parametrize(
    ("service", "feature", "supported"),
    [
        ({"env_file": ".env"}, "key 'env_file'", "command, environment, deploy"),
        ({"profiles": ["debug"]}, "key 'profiles'", "with no local meaning, build"),
        ({"stop_grace_period": "1s"}, "key 'stop_grace_period'", "restart"),
        ({"scale": 2}, "key 'scale'", "deploy"),
        ({"environment": ["A=1"]}, "environment as a list", "a mapping"),
        ({"depends_on": ["b"]}, "depends_on as a list", "service_started | service_healthy"),
        (
            {"depends_on": {"b": {"condition": "service_completed_successfully"}}},
            "condition 'service_completed_successfully'",
            "service_started, service_healthy",
        ),
        ({"depends_on": {"b": {"restart": True}}}, "depends_on b: 'restart'", "condition"),
        ({"deploy": {"resources": {}}}, "deploy key 'resources'", "replicas"),
        ({"healthcheck": {"test": "true"}}, "healthcheck.test 'true'", r"\[CMD, program"),
        ({"healthcheck": {"test": ["CMD-SHELL", "true"]}}, "healthcheck.test", r"\[CMD, program"),
        ({"healthcheck": {"test": ["CMD", "true"], "start_interval": "1s"}}, "'start_interval'", "retries"),
        ({"restart": "always"}, "restart 'always'", "no, on-failure, unless-stopped"),
        ({"restart": "on-failure:3"}, "restart 'on-failure:3'", "no, on-failure, unless-stopped"),
    ],
)
def test_features_the_compose_files_do_not_use_are_refused_by_name(
    tmp_path: Path, service: dict, feature: str, supported: str
) -> None:
    services = {"a": {"command": ["true"], **service}, "b": {"command": ["true"]}}
    with pytest.raises(launcher.ComposeError) as error:
        launcher.load_project(write_compose(tmp_path, services), environ={})
    message = str(error.value)
    assert message.startswith("service 'a': "), message
    assert re.search(f"{feature}.* is not supported by services.up", message), message
    assert re.search(f"supported: .*{supported}", message), message


def test_unknown_top_level_keys_are_refused(tmp_path: Path) -> None:
    path = write_compose(tmp_path, {"a": {"command": ["true"]}}, volumes={"data": {}}, **{"x-anchor": {}})
    with pytest.raises(launcher.ComposeError, match=r"top-level key 'volumes' is not supported.*x-\* fields"):
        launcher.load_project(path, environ={})


@pytest.mark.parametrize("compose", ["docker-compose.yml", "docker-compose.actors.yml"])
def test_the_project_compose_files_use_only_what_the_launcher_supports(compose: str) -> None:
    """Every key of the project's own files is honoured or Docker-only (this is what SUPPORTED is for)."""
    environ = {"ZENOH_CONNECT": "tcp/10.0.0.5:7447", "ZENOH_ACTOR_PASSWORD": "pw"}
    project = launcher.load_project(REPO / compose, env_file=None, environ=environ)
    assert project.services["actor"].restart == "on-failure"


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(launcher.ComposeError, match="compose file not found"):
        launcher.load_project(tmp_path / "nope.yml", environ={})


def test_restart_policies_and_unquoted_no(tmp_path: Path) -> None:
    (tmp_path / "docker-compose.yml").write_text(
        "services:\n"
        "  a: {command: [x], restart: no}\n"
        "  b: {command: [x], restart: on-failure}\n"
        "  c: {command: [x], restart: unless-stopped}\n"
        "  d: {command: [x]}\n"
    )
    services = launcher.load_project(tmp_path / "docker-compose.yml", environ={}).services
    assert [services[name].restart for name in "abcd"] == ["no", "on-failure", "unless-stopped", "no"]


def test_cpuset_reads_as_cpu_ids_and_empty_means_unpinned(tmp_path: Path) -> None:
    last = usable_cpus()[-1]
    services = {
        "pinned": {"command": ["x"], "cpuset": "${PINNED_CPUS:-}"},
        "free": {"command": ["x"], "cpuset": "${FREE_CPUS:-}"},
        "bare": {"command": ["x"]},
    }
    project = launcher.load_project(write_compose(tmp_path, services), environ={"PINNED_CPUS": str(last)})
    assert [project.services[name].cpuset for name in ("pinned", "free", "bare")] == [[last], None, None]


@pytest.mark.parametrize(
    ("cpuset", "message"),
    [
        ("zero", r"service 'a': cpuset: CPU list 'zero': 'zero' is not a CPU id or a range like 0-3"),
        ("1-0", "runs backwards"),
        (
            "4096",
            r"names CPU 4096, which this machine does not offer the launcher \(usable: .*\); leave it empty",
        ),
    ],
)
def test_bad_cpusets_are_refused_before_anything_starts(tmp_path: Path, cpuset: str, message: str) -> None:
    with pytest.raises(launcher.ComposeError, match=message):
        launcher.load_project(
            write_compose(tmp_path, {"a": {"command": ["x"], "cpuset": cpuset}}), environ={}
        )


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
