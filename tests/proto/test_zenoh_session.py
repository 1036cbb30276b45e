"""The Zenoh settings: what a process reads from ``ZENOH_*``."""

from __future__ import annotations

import pytest

from proto.zenoh_session import ZenohSettings


def test_settings_split_comma_lists_and_reject_endpoints_without_protocol(monkeypatch) -> None:
    monkeypatch.setenv("ZENOH_CONNECT", "tcp/a:1, tcp/b:2")
    monkeypatch.setenv("ZENOH_LISTEN", "")
    settings = ZenohSettings()
    assert settings.connect == ["tcp/a:1", "tcp/b:2"]
    assert settings.listen == []
    monkeypatch.setenv("ZENOH_CONNECT", "router:7447")
    with pytest.raises(ValueError, match="needs a protocol"):
        ZenohSettings()


def test_password_never_prints(monkeypatch) -> None:
    monkeypatch.setenv("ZENOH_PASSWORD", "hunter2")
    assert "hunter2" not in repr(ZenohSettings())
