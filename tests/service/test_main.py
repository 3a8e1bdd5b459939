"""The server entry point: configuration errors end the process cleanly; malloc arenas are capped."""

from __future__ import annotations

import sys

import pytest

from service.__main__ import limit_malloc_arenas, main
from service.config import SettingsError, get_settings


def test_public_bind_without_keys_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--host", "0.0.0.0", "--port", "8099"])
    assert exit_info.value.code == 2
    assert "without API keys" in capsys.readouterr().err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_malloc_arenas_cap() -> None:
    assert limit_malloc_arenas(0) is False
    assert limit_malloc_arenas(2) is True


def test_settings_errors_name_each_variable(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Used to print "Input should be less than 1; Input should be greater than 0", naming neither.
    monkeypatch.setenv("ACTIVEFACE_TARGET_FAR", "nan")
    monkeypatch.setenv("ACTIVEFACE_THETA_DEG", "-3")
    with pytest.raises(SystemExit) as exit_info:
        main([])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "ACTIVEFACE_TARGET_FAR: Input should be less than 1" in err
    assert "ACTIVEFACE_THETA_DEG: Input should be greater than or equal to 1" in err

    monkeypatch.delenv("ACTIVEFACE_TARGET_FAR")
    monkeypatch.delenv("ACTIVEFACE_THETA_DEG")
    monkeypatch.setenv("ACTIVEFACE_ENROLLMENT_VIEW_YAWS", "[10, abc")
    with pytest.raises(SettingsError, match="ACTIVEFACE_ENROLLMENT_VIEW_YAWS: not valid JSON"):
        get_settings()
    monkeypatch.setenv("ACTIVEFACE_ENROLLMENT_VIEW_YAWS", "[10, 500]")
    with pytest.raises(SettingsError, match=r"ACTIVEFACE_ENROLLMENT_VIEW_YAWS: view deltas"):
        get_settings()
