"""services.up's reading of compose files: interpolation, .env files, the model (commands,
hostnames, dependency order), and refusals of what the project's compose files do not use.

The launcher on real processes is tests/services/test_up_runs.py.
"""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from proto.cpus import usable_cpus
from services import up as launcher
from tests.services.compose_files import started, write_compose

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
