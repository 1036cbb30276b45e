"""The compose files, offline: schema (check-jsonschema's vendored compose spec), dependencies, command
modules, the launcher's reading of them; the router, its healthcheck and the production ACL for real.

No Docker engine runs here: nothing in this file builds an image or starts a container.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest
import yaml
import zenoh
from pydantic import AliasChoices, SecretStr
from pydantic_settings import BaseSettings

from actors.config import ActorSettings
from deploy.entrypoint import PROJECT_OWNER
from editor_service.settings import EditorSettings
from learner.config import LearnerSettings
from proto.zenoh_session import open_session
from services.router import config_from_file
from services.scheduler import SchedulerSettings
from services.up import ComposeError, load_project

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
PROD = REPO / "docker-compose.prod.yml"
ACTORS = REPO / "docker-compose.actors.yml"
ACL = REPO / "deploy" / "zenoh" / "router.json5"
CHECK_JSONSCHEMA = Path(sys.executable).parent / "check-jsonschema"
SERVICES = ("router", "editor", "scheduler", "learner", "actor")


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def schema_check(*paths: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(CHECK_JSONSCHEMA), "--builtin-schema", "vendor.compose-spec", *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=120,
    )


def raw_services(path: Path) -> dict:
    return yaml.safe_load(path.read_text())["services"]


def test_compose_files_match_the_compose_spec() -> None:
    result = schema_check(COMPOSE, PROD, ACTORS)
    assert result.returncode == 0, result.stdout + result.stderr


def test_schema_check_catches_a_broken_file(tmp_path: Path) -> None:
    broken = tmp_path / "docker-compose.yml"
    broken.write_text("services:\n  a:\n    command: [python]\n    restart_policy_typo: yes\n")
    assert schema_check(broken).returncode != 0


def test_topology_is_complete_and_dependencies_name_services() -> None:
    services = raw_services(COMPOSE)
    assert set(services) == set(SERVICES)
    for name, spec in services.items():
        for dep in spec.get("depends_on", {}):
            assert dep in services, f"{name} depends on unknown {dep}"
    for name in raw_services(PROD):
        assert name in services, f"the production overlay names unknown service {name}"


def command_module(command: list[str]) -> str:
    assert command[:2] == ["python", "-m"], f"{command}: services run `python -m <module>`"
    return command[2]


@pytest.mark.parametrize("service", SERVICES)
def test_every_command_module_exists(service: str) -> None:
    module = command_module(raw_services(COMPOSE)[service]["command"])
    spec = importlib.util.find_spec(module)
    assert spec is not None, f"{service}: python -m {module}: no such module"
    if spec.submodule_search_locations is not None:  # a package runs through its __main__
        assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{module} has no __main__"


def test_launcher_reads_the_compose_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.env"
    empty.write_text("")
    environ = {"ZENOH_PORT": "17001", "EDITOR_PORT": "18001", "ACTORS": "3", "RATIO": "2"}
    project = load_project(COMPOSE, env_file=empty, environ=environ)
    order = project.order
    for name, service in project.services.items():
        for dep in service.depends_on:
            assert order.index(dep) < order.index(name)
    assert order[0] == "router" and order[-1] == "actor"
    services = project.services
    assert services["actor"].replicas == 3
    assert services["router"].environment["ZENOH_LISTEN"] == "tcp/0.0.0.0:17001"
    for name in ("editor", "scheduler", "learner", "actor"):
        assert services[name].environment["ZENOH_CONNECT"] == "tcp/127.0.0.1:17001"
    assert services["editor"].command[-1] == "18001"
    assert services["editor"].healthcheck is not None
    assert services["editor"].healthcheck.argv[-1] == "http://127.0.0.1:18001/readyz"
    assert services["scheduler"].environment["RATIO"] == "2"
    assert services["actor"].environment["TORCH_THREADS"] == "1"
    assert "GEMINI_API_KEY" not in services["editor"].environment  # only passed through when set
    assert {services[n].restart for n in ("router", "editor", "scheduler", "actor")} == {"on-failure"}
    assert services["actor"].depends_on == {
        "router": "service_healthy",
        "scheduler": "service_started",
        "learner": "service_started",
        "editor": "service_healthy",
    }


NOT_PASSED = {
    "editor": {
        "VILTA_ZENOH": "the stack's editor always serves Zenoh",
        "VILTA_EDITOR_ID": "each editor names itself (host and pid)",
    },
    "actor": {"VILTA_ACTOR_ID": "each replica names itself: one value would make the replicas one actor"},
}
"""Settings a service reads that the compose file deliberately does not pass, and why."""


def service_variables(settings: type[BaseSettings]) -> set[str]:
    """The environment variables a settings class reads: each field's alias, or the first of its
    choices (the short name the docs use: ``GAMMA`` of ``GAMMA`` / ``VILTA_LEARNER_GAMMA``)."""
    names = set()
    for field in settings.model_fields.values():
        alias = field.validation_alias
        names.add(alias.choices[0] if isinstance(alias, AliasChoices) else alias)
    assert all(isinstance(name, str) for name in names), names
    return names  # type: ignore[return-value]


def test_the_scheduler_is_passed_every_setting_it_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`docker compose up` can set whatever the scheduler reads (RATIO=2 LEARNED_THREATS=true
    ADAPTIVE_RATIO=true runs vilta-auto's scheduler), and a value given reaches it unchanged."""
    missing = service_variables(SchedulerSettings) - set(raw_services(COMPOSE)["scheduler"]["environment"])
    assert not missing, f"docker-compose.yml's scheduler is not passed {sorted(missing)}"
    empty = tmp_path / "empty.env"
    empty.write_text("")
    given = {name: f"given-{name}" for name in service_variables(SchedulerSettings)}
    passed = load_project(COMPOSE, env_file=empty, environ=given).services["scheduler"].environment
    assert {name: passed.get(name) for name in given} == given
    switches = {"LEARNED_THREATS": "true", "ADAPTIVE_RATIO": "true"}
    environment = load_project(COMPOSE, env_file=empty, environ=switches).services["scheduler"].environment
    for name in service_variables(SchedulerSettings):
        monkeypatch.delenv(name, raising=False)
    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    settings = SchedulerSettings.load()
    assert settings.learned_threats and settings.adaptive_ratio
    assert settings.ratio == SchedulerSettings.model_fields["ratio"].default  # the empty ones stay unset


@pytest.mark.parametrize(
    ("service", "settings"),
    [("editor", EditorSettings), ("learner", LearnerSettings), ("actor", ActorSettings)],
    ids=["editor", "learner", "actor"],
)
def test_every_service_is_passed_every_setting_it_reads(
    service: str, settings: type[BaseSettings], tmp_path: Path
) -> None:
    """A setting in .env or given to `docker compose` reaches the service: a compose file passes only
    the variables its service's environment names (the launcher, like compose, reads .env for those)."""
    not_passed = set(NOT_PASSED.get(service, {}))
    for path in (COMPOSE, ACTORS) if service == "actor" else (COMPOSE,):
        passed = set(raw_services(path)[service]["environment"])
        missing = service_variables(settings) - passed - not_passed
        assert not missing, f"{path.name}'s {service} is not passed {sorted(missing)}"
        assert not passed & not_passed
    bare = {
        name
        for name, value in raw_services(COMPOSE)[service]["environment"].items()
        if value is None and name in service_variables(settings)
    }
    dotenv = tmp_path / ".env"
    dotenv.write_text("".join(f"{name}=from-dotenv-{name}\n" for name in sorted(bare)))
    environment = load_project(COMPOSE, env_file=dotenv, environ={}).services[service].environment
    assert {name: environment.get(name) for name in bare} == {name: f"from-dotenv-{name}" for name in bare}


def test_env_example_names_every_setting_a_service_is_passed() -> None:
    """.env.example, the list a newcomer copies to .env, names every variable the compose file hands
    its services (a key without a value, or a ``${VAR}`` in a value), commented out where the default
    stands."""
    named = set(re.findall(r"^#? ?([A-Z][A-Z0-9_]*)=", (REPO / ".env.example").read_text(), re.MULTILINE))
    handed: set[str] = set()
    for service in raw_services(COMPOSE).values():
        for key, value in service["environment"].items():
            handed |= {key} if value is None else set(re.findall(r"\$\{([A-Z][A-Z0-9_]*)", str(value)))
    missing = sorted(handed - named)
    assert not missing, f".env.example does not name {missing}"


# Keys Docker Engine 20.10 (Debian stable) refuses: healthcheck start_interval needs Engine >= 25.
NEWER_ENGINE_KEYS = {"healthcheck": {"start_interval"}}


@pytest.mark.parametrize("path", [COMPOSE, PROD, ACTORS], ids=lambda p: p.name)
def test_compose_files_run_on_engine_20_10(path: Path) -> None:
    for name, spec in raw_services(path).items():
        for section, keys in NEWER_ENGINE_KEYS.items():
            used = keys & set(spec.get(section) or {})
            assert not used, f"{path.name}: {name}.{section} uses {used} (needs Docker Engine >= 25)"


@pytest.mark.parametrize("path", [COMPOSE, PROD, ACTORS], ids=lambda p: p.name)
def test_a_finished_run_stays_finished(path: Path) -> None:
    """No file restarts a clean exit: the services exit 0 at the end of a run (VILTA_EXIT_ON_STOP),
    and ``unless-stopped``/``always`` would start them again, so ``docker compose up`` never ends."""
    for name, spec in raw_services(path).items():
        assert spec.get("restart", "no") in ("no", "on-failure"), f"{path.name}: {name}"


def test_the_run_length_is_the_learners_default_unless_given(tmp_path: Path) -> None:
    """STEPS passes through bare: `docker compose up` and `make train` run the learner's budget."""
    assert raw_services(COMPOSE)["learner"]["environment"]["STEPS"] is None
    empty = tmp_path / "empty.env"
    empty.write_text("")
    assert "STEPS" not in load_project(COMPOSE, env_file=empty, environ={}).services["learner"].environment
    given = load_project(COMPOSE, env_file=empty, environ={"STEPS": "300"}).services["learner"]
    assert given.environment["STEPS"] == "300"


def test_the_services_that_write_runs_see_whose_project_it_is() -> None:
    """The entrypoint finds the host's user from the project's files (deploy/entrypoint.py)."""
    for name in ("editor", "learner"):
        volumes = raw_services(COMPOSE)[name]["volumes"]
        assert "./runs:/app/runs" in volumes
        assert f"./docker-compose.yml:{PROJECT_OWNER}:ro" in volumes


def test_one_build_for_the_one_image() -> None:
    """Only the router builds; every service runs that image (compose builds it once, before any starts)."""
    services = raw_services(COMPOSE)
    assert [name for name, spec in services.items() if "build" in spec] == ["router"]
    assert len({spec["image"] for spec in services.values()}) == 1


def test_remote_actors_are_the_main_files_actors_joining_as_vilta_actor() -> None:
    """docker-compose.actors.yml's actor is docker-compose.yml's, less its dependencies on the main
    host's services, plus the remote router and the production overlay's actor user."""
    main, remote = raw_services(COMPOSE)["actor"], raw_services(ACTORS)["actor"]
    assert set(raw_services(ACTORS)) == {"actor"}
    assert "depends_on" not in remote
    for key in ("command", "deploy", "restart", "init", "logging"):
        assert remote[key] == main[key], key
    assert remote["image"] == main["image"]
    assert remote["build"] == raw_services(COMPOSE)["router"]["build"]
    main_env = {k: v for k, v in main["environment"].items() if not k.startswith("ZENOH_")}
    remote_env = {k: v for k, v in remote["environment"].items() if not k.startswith("ZENOH_")}
    assert remote_env == main_env
    prod_actor = raw_services(PROD)["actor"]["environment"]
    assert remote["environment"]["ZENOH_USER"] == prod_actor["ZENOH_USER"] == "vilta-actor"
    assert remote["environment"]["ZENOH_PASSWORD"].startswith("${ZENOH_ACTOR_PASSWORD:?")
    assert remote["environment"]["ZENOH_CONNECT"].startswith("${ZENOH_CONNECT:?")


def test_launcher_reads_the_actors_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.env"
    empty.write_text("")
    environ = {"ZENOH_CONNECT": "tcp/10.0.0.5:7447", "ZENOH_ACTOR_PASSWORD": "pw", "ACTORS": "3"}
    project = load_project(ACTORS, env_file=empty, environ=environ)
    actor = project.services["actor"]
    assert project.order == ["actor"] and actor.replicas == 3
    assert actor.environment["ZENOH_CONNECT"] == "tcp/10.0.0.5:7447"
    assert actor.environment["ZENOH_USER"] == "vilta-actor"
    with pytest.raises(ComposeError, match="ZENOH_CONNECT"):
        load_project(ACTORS, env_file=empty, environ={"ZENOH_ACTOR_PASSWORD": "pw"})


def test_no_secret_values_in_the_compose_files() -> None:
    for path in (COMPOSE, PROD, ACTORS):
        for name, spec in raw_services(path).items():
            for key, value in (spec.get("environment") or {}).items():
                if any(word in key for word in ("KEY", "PASSWORD", "TOKEN")):
                    assert value is None or str(value).startswith("${"), f"{path.name}: {name}.{key}"


# -- the router and its healthcheck ----------------------------------------------------------------


def run_health(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.health", *args],
        cwd=REPO,
        env={**os.environ, **(env or {})},
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_router_runs_until_sigterm_and_is_healthy() -> None:
    port = free_port()
    env = {**os.environ, "ZENOH_LISTEN": f"tcp/127.0.0.1:{port}", "ZENOH_CONNECT": f"tcp/127.0.0.1:{port}"}
    router = subprocess.Popen(
        [sys.executable, "-m", "services.router"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert router.stdout is not None
        line = router.stdout.readline()  # the readiness line comes first
        assert line.startswith("router ready"), line
        assert run_health("zenoh", "--timeout", "5", env=env).returncode == 0  # ZENOH_CONNECT from env
        router.send_signal(signal.SIGTERM)
        assert router.wait(timeout=30) == 0
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()


def test_router_and_editor_exit_0_on_the_learners_stop_after_a_finished_run() -> None:
    """What makes a plain `docker compose up` end: the learner's `stop` on vilta/control."""
    from proto.chunks import ControlMessage
    from proto.keys import CONTROL

    zport, hport = free_port(), free_port()
    env = {
        **os.environ,
        "ZENOH_LISTEN": f"tcp/127.0.0.1:{zport}",
        "ZENOH_CONNECT": f"tcp/127.0.0.1:{zport}",
        "VILTA_EXIT_ON_STOP": "1",
        "VILTA_EDIT_LOG": "",
    }
    router = subprocess.Popen(
        [sys.executable, "-m", "services.router"], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    editor = None
    try:
        assert router.stdout is not None and router.stdout.readline().startswith("router ready")
        editor = subprocess.Popen(
            [sys.executable, "-m", "editor_service", "--host", "127.0.0.1", "--port", str(hport)],
            cwd=REPO,
            env={k: v for k, v in env.items() if k != "ZENOH_LISTEN"},  # the router's, not its own
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 90
        while run_health("http", "--quiet", f"http://127.0.0.1:{hport}/readyz").returncode != 0:
            assert time.monotonic() < deadline and editor.poll() is None, "the editor never became ready"
            time.sleep(0.5)
        session = open_session(mode="client", connect=[f"tcp/127.0.0.1:{zport}"])
        try:
            session.put(CONTROL, ControlMessage(command="drain", reason="not the end").model_dump_json())
            time.sleep(1.0)
            assert router.poll() is None and editor.poll() is None  # a drain is not a stop
            session.put(CONTROL, ControlMessage(command="stop", reason="run t finished").model_dump_json())
            assert editor.wait(timeout=60) == 0
        finally:
            session.close()
        assert router.wait(timeout=30) == 0
    finally:
        for proc in (editor, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


def test_zenoh_healthcheck_fails_without_a_router() -> None:
    result = run_health("zenoh", "--timeout", "0.5", f"tcp/127.0.0.1:{free_port()}")
    assert result.returncode == 1 and "unhealthy" in result.stderr


class _Status(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        self.send_response(200 if self.path == "/readyz" else 503)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


def test_http_healthcheck() -> None:
    server = HTTPServer(("127.0.0.1", 0), _Status)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        assert run_health("http", f"{base}/readyz").returncode == 0
        assert run_health("http", f"{base}/other").returncode == 1
    finally:
        server.shutdown()
        server.server_close()
    assert run_health("http", "--timeout", "1", f"http://127.0.0.1:{free_port()}/readyz").returncode == 1


def test_router_prints_the_production_config(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "services.router", "--print-config"],
        cwd=REPO,
        env={**os.environ, "ZENOH_CONFIG": str(ACL), "ZENOH_LISTEN": "tcp/0.0.0.0:7447"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    config = json.loads(result.stdout)
    assert config["mode"] == "router"
    assert config["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]
    assert config["access_control"]["enabled"] is True
    assert config["access_control"]["default_permission"] == "deny"


def test_production_acl_lets_actors_do_their_job_and_nothing_more(tmp_path: Path) -> None:
    """The router of the production profile, for real: authentication and every actor permission."""
    credentials = tmp_path / "credentials"
    credentials.write_text("vilta-service:service-pw\nvilta-actor:actor-pw\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = config_from_file(ACL, [endpoint])
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(credentials)))
    router = zenoh.open(config)
    service = open_session(connect=[endpoint], user="vilta-service", password=SecretStr("service-pw"))
    actor = open_session(connect=[endpoint], user="vilta-actor", password=SecretStr("actor-pw"))
    try:
        at_service: list[str] = []
        at_actor: list[str] = []
        sub_all = service.declare_subscriber(
            "vilta/**", lambda s: at_service.append(f"{s.key_expr}={s.payload.to_bytes().decode()}")
        )
        sub_policy = actor.declare_subscriber(
            "vilta/policy", lambda s: at_actor.append(f"policy={s.payload.to_bytes().decode()}")
        )
        sub_edit = actor.declare_subscriber("vilta/edit/**", lambda s: at_actor.append("edit-put"))
        schedule = service.declare_queryable(
            "vilta/schedule", lambda q: (q.reply("vilta/schedule", b"episode"), q.drop())
        )
        secret = service.declare_queryable(
            "vilta/learner/**", lambda q: (q.reply("vilta/learner/x", b"secret"), q.drop())
        )
        time.sleep(1.0)  # declarations travel through the router
        token = actor.liveliness().declare_token("vilta/alive/actor/1")
        learner_token = service.liveliness().declare_token("vilta/alive/learner/run-1")
        seen_alive: list[str] = []
        watch = actor.liveliness().declare_subscriber(
            "vilta/alive/**", lambda s: seen_alive.append(str(s.key_expr)), history=True
        )
        actor.put("vilta/transitions/1", b"chunk")
        actor.put("vilta/policy", b"forged")
        actor.put("vilta/control", b"forged")
        service.put("vilta/policy", b"weights")
        service.put("vilta/edit/1", b"x")
        replies = [r.ok.payload.to_bytes() for r in actor.get("vilta/schedule", timeout=3) if r.ok]
        stolen = [r.ok.payload.to_bytes() for r in actor.get("vilta/learner/x", timeout=1) if r.ok]
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not ("vilta/transitions/1=chunk" in at_service and at_actor):
            time.sleep(0.05)

        # Liveliness travels through the router too; on a loaded machine a token can take longer
        # than one query's timeout to reach the other session, so ask again until the deadline.
        def alive_seen_by(session: zenoh.Session) -> list[str]:
            return [str(r.ok.key_expr) for r in session.liveliness().get("vilta/alive/**", timeout=3) if r.ok]

        learner = "vilta/alive/learner/run-1"
        both = {"vilta/alive/actor/1", learner}
        deadline = time.monotonic() + 15
        while True:
            alive, actor_sees = alive_seen_by(service), alive_seen_by(actor)
            seen = set(alive) == both and learner in actor_sees and learner in seen_alive
            if seen or time.monotonic() >= deadline:
                break
            time.sleep(0.2)
        assert "vilta/transitions/1=chunk" in at_service  # actors put transitions
        assert replies == [b"episode"]  # ... query the schedule
        assert "policy=weights" in at_actor  # ... receive the policy
        assert set(alive) == both  # ... declare liveliness
        # ... and see who lives: an actor sends its chunks only while a learner is alive
        assert "vilta/alive/learner/run-1" in actor_sees
        assert "vilta/alive/learner/run-1" in seen_alive
        assert "vilta/policy=forged" not in at_service and "vilta/control=forged" not in at_service
        assert stolen == []  # ... and nothing more
        assert "edit-put" not in at_actor
        for entity in (token, learner_token, watch, sub_all, sub_policy, sub_edit, schedule, secret):
            entity.undeclare()
    finally:
        for session in (actor, service, router):
            session.close()
