"""Whom the image's entrypoint (deploy/entrypoint.py) runs a service as: the owner of the host's files.

No container here: ``target_ids`` reads the environment and the owners of two host paths, which
these tests make with ``os.chown`` where they run as root (else they are skipped).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from deploy import entrypoint

needs_root = pytest.mark.skipif(os.getuid() != 0, reason="chown to other users needs root")


@pytest.fixture
def host(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[Path, Path]:
    """A project file and a runs folder, both root's, and no VILTA_UID/VILTA_GID."""
    monkeypatch.delenv("VILTA_UID", raising=False)
    monkeypatch.delenv("VILTA_GID", raising=False)
    project = tmp_path / "docker-compose.yml"
    project.write_text("services: {}\n")
    runs = tmp_path / "runs"
    runs.mkdir()
    return runs, project


def chown(path: Path, uid: int, gid: int) -> Path:
    os.chown(path, uid, gid)
    return path


def test_the_environment_wins(host: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    runs, project = host
    monkeypatch.setenv("VILTA_UID", "4321")
    assert entrypoint.target_ids(runs, project) == (4321, 4321)
    monkeypatch.setenv("VILTA_GID", "99")
    assert entrypoint.target_ids(runs, project) == (4321, 99)


def test_a_non_numeric_id_is_an_error(host: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VILTA_UID", "alice")
    with pytest.raises(SystemExit, match="VILTA_UID='alice'"):
        entrypoint.target_ids(*host)


@needs_root
def test_a_users_runs_folder_names_the_user(host: tuple[Path, Path]) -> None:
    runs, project = host
    chown(runs, 1234, 1235)
    assert entrypoint.target_ids(runs, project) == (1234, 1235)


@needs_root
def test_a_runs_folder_docker_created_falls_back_to_the_projects_owner(host: tuple[Path, Path]) -> None:
    runs, project = host
    # runs is root's, as Docker leaves a missing bind-mount source: the project's owner decides.
    chown(project, 1234, 1235)
    assert entrypoint.target_ids(runs, project) == (1234, 1235)
    runs.rmdir()
    assert entrypoint.target_ids(runs, project) == (1234, 1235)


def test_a_root_project_runs_as_root(host: tuple[Path, Path]) -> None:
    runs, project = host
    if project.stat().st_uid != 0:
        pytest.skip("the files made here are not root's")
    assert entrypoint.target_ids(runs, project) == (0, 0)


def test_nothing_known_means_1000(host: tuple[Path, Path]) -> None:
    runs, project = host
    runs.rmdir()
    project.unlink()
    assert entrypoint.target_ids(runs, project) == (entrypoint.DEFAULT_ID, entrypoint.DEFAULT_ID)
