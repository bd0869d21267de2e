"""The JIT extensions' cache key (opengs_fusion/native_build.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

import opengs_fusion.native_build as nb


def test_build_key_separates_the_ninja_binaries_on_path(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Two ninja versions record a build command's hash differently, so processes finding different ninjas (an
    activated virtual environment's, the system's) must not share a build folder: each would rebuild the other's."""
    (tmp_path / "a.cpp").write_text("int f() { return 1; }\n")
    monkeypatch.setattr(nb.shutil, "which", lambda name: "/usr/bin/ninja")
    system = nb.build_key(tmp_path, ["a.cpp"], ["-O3"])
    assert system == nb.build_key(tmp_path, ["a.cpp"], ["-O3"])  # stable
    monkeypatch.setattr(nb.shutil, "which", lambda name: str(tmp_path / "venv" / "bin" / "ninja"))
    assert nb.build_key(tmp_path, ["a.cpp"], ["-O3"]) != system
    monkeypatch.setattr(nb.shutil, "which", lambda name: None)
    assert nb.ninja_binary() == ""
    (tmp_path / "a.cpp").write_text("int f() { return 2; }\n")
    assert nb.build_key(tmp_path, ["a.cpp"], ["-O3"]) != system
