"""``evpr serve`` argument and environment handling (no port is bound: it fails first)."""

from __future__ import annotations

import argparse

import pytest

from evpr.cli import main as evpr_main
from evpr.core.errors import EvprError
from service.cli import register, settings_from_args


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


def test_flags_override_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("EVPR_WORKERS", "3")
    monkeypatch.setenv("EVPR_PORT", "9001")
    monkeypatch.setenv("EVPR_API_KEY", "k")
    s = settings_from_args(_args("--index", str(tmp_path), "--port", "9002"))
    assert (s.workers, s.port, s.api_key, s.index_dir) == (3, 9002, "k", tmp_path)
    assert s.models_dir is None and s.host == "127.0.0.1"


def test_bad_settings_name_the_variable(monkeypatch):
    monkeypatch.setenv("EVPR_MAX_QUEUE", "lots")
    with pytest.raises(EvprError, match="max_queue.*EVPR_MAX_QUEUE"):
        settings_from_args(_args())
    monkeypatch.delenv("EVPR_MAX_QUEUE")
    with pytest.raises(EvprError, match="workers"):
        settings_from_args(_args("--workers", "0"))
    for port in ("99999", "-1"):  # not a traceback from bind() later
        with pytest.raises(EvprError, match="port.*EVPR_PORT"):
            settings_from_args(_args("--port", port))


def test_serve_refuses_missing_or_mismatched_directories(
    models_dir, mismatched_index, capsys, monkeypatch
):
    monkeypatch.delenv("EVPR_INDEX_DIR", raising=False)
    monkeypatch.delenv("EVPR_MODELS_DIR", raising=False)
    assert evpr_main(["serve", "--models", str(models_dir)]) == 2
    assert "needs --index" in capsys.readouterr().err
    argv = ["serve", "--index", str(mismatched_index), "--models", str(models_dir)]
    assert evpr_main(argv) == 2
    err = capsys.readouterr().err
    assert "does not match" in err and "Traceback" not in err
