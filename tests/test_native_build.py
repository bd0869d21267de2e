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


def test_needs_build_says_when_the_next_load_compiles(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The viewer announces the minute of a first build; nothing to announce once a binary is cached, once loaded or
    failed, or when the extension is disabled."""
    (tmp_path / "a.cpp").write_text("int f() { return 1; }\n")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    ext = nb.JitExtension("test kernel", "ogsf_test", "t_", tmp_path, ("a.cpp",), ("-O2",), (), disable_env="OGSF_T")
    assert ext.needs_build()
    ext.build_dir().mkdir(parents=True)
    (ext.build_dir() / "ogsf_test.so").write_bytes(b"")
    assert not ext.needs_build()
    other = nb.JitExtension("test kernel", "ogsf_test", "u_", tmp_path, ("a.cpp",), ("-O2",), (), disable_env="OGSF_T")
    assert other.needs_build()
    monkeypatch.setenv("OGSF_T", "0")
    assert not other.needs_build()
    monkeypatch.delenv("OGSF_T")
    other.error = "build failed"
    assert not other.needs_build()
